"""Packet plant (ns-3) speed: simulated seconds per wall second with a 10 ms sample period.

    .venv/bin/python bench/bench_packet.py [--repeat 3]

The sampled loop of the other models (``sample``, ``set_mark_probability``,
``advance``) at a fixed p near the fluid model's p0 for the case's q0.  Target: at
least 15 simulated s per wall s for N = 40, C = 250 packets/s (the seed's real plant);
the figure for N = 60, C = 3750 is stated without a target.  Each row is the best of
``--repeat`` runs (the machine is shared); the CPU-time rate (the process's own CPU
seconds) is what an idle machine would give.  The one-off costs (importing cppyy and
ns-3, compiling the plant's C++ helper, building the first network) are printed
apart.  Without ns-3 it says so and exits 0 (``make ns3`` installs it).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

from aqm_plant import packet_ns3

from bench_plant import time_loop
from summary import record

CASES = [
    # name, (N, C, Tp, q0), simulated seconds, target [sim s / wall s]
    ("N=40, C=250, Tp=0.3 (seed's real plant)", (40, 250.0, 0.3, 100.0), 60.0, 15.0),
    ("N=60, C=3750, Tp=0.2", (60, 3750.0, 0.2, 175.0), 10.0, None),
    ("N=40, C=250, paper_robustness scenario", (40, 250.0, 0.3, 100.0), 60.0, None),
]


def values_for(name: str, N: float, C: float, Tp: float, q0: float) -> dict:
    R0 = q0 / C + Tp
    W0 = R0 * C / N
    v = dict(model="packet", N=float(N), C=C, Tp=Tp, p_init=2.0 / W0 ** 2, dt=0.001,
             sample_period=0.01, buffer=10 * q0)
    if "robustness" in name:
        v["scenario"] = "paper_robustness"
    return v


def measure(values: dict, sim_seconds: float) -> tuple[float, float, float]:
    """(build wall s, sim s per wall s, sim s per CPU s) of the sampled loop."""
    from aqm_plant.simulator import PlantSimulator

    t0 = time.perf_counter()
    sim = PlantSimulator(values)
    build = time.perf_counter() - t0
    return (build, *time_loop(sim, sim_seconds, values["p_init"]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per case; the best is shown")
    args = ap.parse_args()
    if not packet_ns3.available():
        print(f"skipped: {packet_ns3.SKIP_REASON}")
        for name, _case, _s, target in CASES[:2]:
            record(f"packet plant (ns-3), {name}", None, "sim s / wall s", target,
                   higher_is_better=True, note="skipped: ns-3 is not importable (make ns3)",
                   bench="packet")
        return 0
    start = time.perf_counter()
    packet_ns3.load()
    t = packet_ns3.load_times()
    print(f"python {platform.python_version()}, {platform.machine()}, ns-3 {packet_ns3.installed_version()}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"one-off: import cppyy + 8 ns-3 modules {t.import_seconds:.2f} s, compile the plant helper "
          f"{t.jit_seconds:.2f} s (wall {time.perf_counter() - start:.2f} s)")
    record("packet plant: import cppyy + ns-3 (one-off)", t.import_seconds, "s", None,
           note=f"compile the plant helper {t.jit_seconds:.2f} s", bench="packet")
    print(f"| {'case':42s} | {'build s':>7s} | {'sim s / wall s':>14s} | {'sim s / CPU s':>13s} | "
          f"{'target':>12s} |")
    print(f"|{'-' * 44}|{'-' * 8}:|{'-' * 15}:|{'-' * 14}:|{'-' * 13}:|")
    first = True
    for name, case, seconds, target in CASES:
        runs = [measure(values_for(name, *case), seconds) for _ in range(args.repeat)]
        build = runs[0][0] if first else min(r[0] for r in runs)
        rate, cpu_rate = max(r[1] for r in runs), max(r[2] for r in runs)
        first = False
        mark = "" if target is None else (f">= {target:g}" + (" ok" if rate >= target else " MISSED"))
        record(f"packet plant (ns-3), {name}", rate, "sim s / wall s", target,
               higher_is_better=True, note=f"{cpu_rate:.1f} sim s per CPU s; build {build:.2f} s",
               bench="packet")
        print(f"| {name:42s} | {build:7.2f} | {rate:14.1f} | {cpu_rate:13.1f} | {mark:>12s} |")
    print("build s: building the network (the first row: the first build in the process, which "
          "also compiles the helper's templates; the others: the best rebuild)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
