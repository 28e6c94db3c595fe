"""Plant model speed: simulated seconds per wall second at dt = 1 ms, side by side with the
previous implementation, and how the per-flow model's cost grows with N.

    .venv/bin/python bench/bench_plant.py [--repeat 5] [--previous REV]

Prints two tables.  Targets (issue 11): the fluid model >= 1,000 simulated s per wall
s; the per-flow model linear in N and >= 50 s/s at N = 1,000.  Each figure is the best
of ``--repeat`` runs (the machine is shared: the best run is the least disturbed one),
and the runs of the current and of the previous implementation alternate, so both see
the same load.  Each figure is given per wall second (the target's unit) and per CPU
second of the process (what an idle machine shows; on a loaded one the wall figure
drops with the share of a core the process gets).  The previous implementation is the ``aqm_plant`` package as it was at
git revision ``--previous`` (default: the commit before issue 11's optimisation), read
with ``git show`` into a temporary package; without git that column is left out.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from aqm_plant.simulator import PlantSimulator

from summary import cpu_model, record

ROOT = Path(__file__).resolve().parents[1]
#: the aqm_plant package before issue 11's optimisation of the fluid model
PREVIOUS = "01e5ffd"
FLUID_TARGET = 1000.0
FLOWS_TARGET = 50.0
FLOWS_N = (100, 300, 1000, 3000, 10000)


def operating_point(N: float, C: float, Tp: float, q0: float) -> dict:
    """The equilibrium (q0, W0, p0) of the network as the initial state; buffer 10 q0."""
    R0 = q0 / C + Tp
    W0 = R0 * C / N
    return dict(N=N, C=C, Tp=Tp, q_init=q0, W_init=W0, p_init=2.0 / W0 ** 2, buffer=10 * q0)


def flows_case(N: int) -> dict:
    """N flows at the seed plant's point scaled with N (W0 = 4.375, p0 = 0.104)."""
    return dict(operating_point(N, 6.25 * N, 0.3, 2.5 * N), model="flows")


FLUID_CASES = [
    # name, plant values, simulated seconds
    ("fluid, seed plant N=40", operating_point(40, 250, 0.3, 100), 100.0),
    ("fluid, paper_robustness scenario", dict(operating_point(40, 250, 0.3, 100),
                                              scenario="paper_robustness"), 100.0),
]


def load_previous(rev: str):
    """``PlantSimulator`` of the aqm_plant package at git revision ``rev`` (None: no git)."""
    try:
        names = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", rev,
                                "src/aqm_plant/aqm_plant/"], capture_output=True, text=True,
                               check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        return None
    tmp = Path(tempfile.mkdtemp(prefix="aqm_plant_prev."))
    pkg = tmp / "aqm_plant_prev"
    pkg.mkdir()
    for name in names:
        if name.endswith(".py"):
            text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{name}"],
                                  capture_output=True, text=True, check=True).stdout
            (pkg / os.path.basename(name)).write_text(text)
    sys.path.insert(0, str(tmp))
    return importlib.import_module("aqm_plant_prev.simulator").PlantSimulator


def measure(simulator, values: dict, sim_seconds: float) -> tuple[float, float]:
    """Simulated s per wall s and per CPU s of the sampled loop (sample + set p + advance).

    On a loaded machine the process waits for a core: the wall figure drops, the CPU
    figure (``time.process_time``) stays what an idle machine would show.
    """
    sim = simulator(dict(values, dt=0.001, sample_period=0.01))
    return time_loop(sim, sim_seconds, values["p_init"])


def time_loop(sim, sim_seconds: float, p: float) -> tuple[float, float]:
    """Simulated s per wall s and per CPU s of ``sim``'s sampled loop (10 ms samples), p held."""
    n = int(round(sim_seconds / 0.01))
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(n):
        sim.sample()
        sim.set_mark_probability(p)
        sim.advance()
    return (sim_seconds / (time.perf_counter() - wall),
            sim_seconds / (time.process_time() - cpu))


def best(simulators, values, seconds, repeat):
    """Best (wall, CPU) rates of each simulator, their runs alternating."""
    rates = [[] for _ in simulators]
    for _ in range(repeat):
        for i, s in enumerate(simulators):
            rates[i].append(measure(s, values, seconds))
    return [(max(w for w, _ in r), max(c for _, c in r)) for r in rates]


def _verdict(wall: float, cpu: float, target: float) -> str:
    """``ok``; ``ok/CPU`` when only the per-CPU-second figure reaches the target (a loaded
    machine: the process had less than a core); else ``MISSED``."""
    if wall >= target:
        return "ok"
    return "ok/CPU" if cpu >= target else "MISSED"


def machine() -> str:
    return (f"python {platform.python_version()}, {cpu_model()}, {os.cpu_count()} cores, "
            f"load average {os.getloadavg()[0]:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs per case; the best is shown")
    ap.add_argument("--previous", default=PREVIOUS, metavar="REV",
                    help=f"git revision of the previous implementation (default {PREVIOUS})")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error(f"--repeat {args.repeat} must be >= 1")
    previous = load_previous(args.previous)
    print(machine())
    print("dt = 1 ms, sample period 10 ms; the loop is sample(), set_mark_probability(), advance()")
    print()
    print(f"| {'case':34s} | {'sim s / wall s':>14s} | {'sim s / CPU s':>13s} | {'us / dt step':>12s} "
          f"| {'target':>14s} | {'previous (' + args.previous + ')':>20s} | {'speed-up':>8s} |")
    print(f"|{'-' * 36}|{'-' * 15}:|{'-' * 14}:|{'-' * 13}:|{'-' * 15}:|{'-' * 21}:|{'-' * 9}:|")
    for name, values, seconds in FLUID_CASES:
        sims = [PlantSimulator] + ([previous] if previous else [])
        rates = best(sims, values, seconds, args.repeat)
        (wall, cpu) = rates[0]
        mark = f">= {FLUID_TARGET:g} " + _verdict(wall, cpu, FLUID_TARGET)
        prev = f"{rates[1][0]:7.0f} wall {rates[1][1]:5.0f} CPU" if previous else f"{'-':>20s}"
        ratio = f"{cpu / rates[1][1]:8.2f}" if previous else f"{'-':>8s}"
        record(f"fluid model, {name}", wall, "sim s / wall s", FLUID_TARGET, higher_is_better=True,
               reference=f"previous implementation ({args.previous})" if previous else "",
               reference_value=rates[1][0] if previous else None,
               note=f"{cpu:.0f} sim s per CPU s", bench="plant")
        print(f"| {name:34s} | {wall:14.0f} | {cpu:13.0f} | {1e3 / cpu:12.2f} | {mark:>14s} | {prev} "
              f"| {ratio} |")
    print()
    print("per-flow model (N flows at the seed plant's point scaled with N: C = 6.25 N, q0 = 2.5 N)")
    print()
    print(f"| {'N':>6s} | {'sim s / wall s':>14s} | {'sim s / CPU s':>13s} | {'us / dt step':>12s} "
          f"| {'ns / flow / step':>16s} | {'growth exponent':>15s} | {'target':>14s} |")
    print(f"|{'-' * 7}:|{'-' * 15}:|{'-' * 14}:|{'-' * 13}:|{'-' * 17}:|{'-' * 16}:|{'-' * 15}:|")
    last = None
    costs = []
    for N in FLOWS_N:
        seconds = max(2.0, 20.0 * 1000 / N)
        wall, cpu = best([PlantSimulator], flows_case(N), seconds, args.repeat)[0]
        step_us = 1e3 / cpu
        growth = (f"{math.log(step_us / last[1]) / math.log(N / last[0]):15.2f}" if last
                  else f"{'':15s}")
        mark = f">= {FLOWS_TARGET:g} " + _verdict(wall, cpu, FLOWS_TARGET) if N == 1000 else ""
        print(f"| {N:6d} | {wall:14.1f} | {cpu:13.1f} | {step_us:12.2f} | {1e3 * step_us / N:16.1f} "
              f"| {growth} | {mark:>14s} |")
        if N == 1000:
            record("per-flow model, N = 1000", wall, "sim s / wall s", FLOWS_TARGET,
                   higher_is_better=True, note=f"{cpu:.1f} sim s per CPU s", bench="plant")
        last = (N, step_us)
        costs.append((N, step_us))
    # least-squares fit of the cost per step: a + b N
    n = len(costs)
    mN = sum(N for N, _ in costs) / n
    mc = sum(c for _, c in costs) / n
    b = sum((N - mN) * (c - mc) for N, c in costs) / sum((N - mN) ** 2 for N, _ in costs)
    print()
    print(f"fit of the cost per dt step: {mc - b * mN:.1f} us + {1e3 * b:.2f} ns x N")
    (n0, c0), (n1, c1) = costs[0], costs[-1]
    record(f"per-flow model cost growth N = {n0} .. {n1} (exponent, 1 = linear)",
           math.log(c1 / c0) / math.log(n1 / n0), "", None,
           note=f"cost per dt step {mc - b * mN:.1f} us + {1e3 * b:.2f} ns x N; "
                + ", ".join(f"N={N}: {c:.0f} us" for N, c in costs), bench="plant")
    print()
    print("us / dt step from the CPU figure; speed-up: CPU figures, current / previous; growth "
          "exponent: log(cost ratio) / log(N ratio) between neighbouring rows (1 = linear); "
          "ok/CPU: the target is met per CPU second, not per wall second (the load average "
          "says why)")
    print(machine())


if __name__ == "__main__":
    main()
