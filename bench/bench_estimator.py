"""Cost of the online network estimator per telemetry sample (issue 17), beside the PID's.

    scripts/isolated .venv/bin/python bench/bench_estimator.py [--samples 6000] [--rounds 7]

The estimator runs in the tuner at the telemetry rate (100 Hz: one update per 10 ms
sample).  This times, per sample, over the telemetry of a closed-loop run of the paper's
example (fluid plant, the PID with its default gains, 60 s), in interleaved rounds:

- ``update``: ``NetworkEstimator.update(NetworkObservation.from_telemetry(row))``, what
  the tuner will do with each telemetry message once it is parsed (``from_telemetry``
  included);
- ``update + values``: and the key/values of ``~/network_estimate`` (if it publishes every
  sample);
- the reference, in the same rounds: the PID's ``law.update(t, q)`` and ``law.state()``,
  what the controller computes per sample.

It prints the best and the median of the rounds and the ratio estimator / PID per round
(median and range), and records the figure for ``make bench`` (bench/summary.py).  The
machine is shared: the ratio is the figure that means something, the microseconds are
this machine's at its load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from summary import record  # noqa: E402

#: the figure's target: 1 % of the 10 ms sample period
TARGET_US = 100.0


def telemetry_rows(samples: int) -> list[dict]:
    """Telemetry of the loop, with the observation contract's keys the fluid model does not
    publish yet derived from what it does (as scripts/estimator_offline.py does)."""
    from aqm_pid_controller.registry import make_law
    from aqm_plant.simulator import PlantSimulator

    sim = PlantSimulator({"N": 40.0, "C": 250.0, "Tp": 0.3})
    law = make_law({})
    period = sim.sample_period_ns * 1e-9
    rows, c = [], dict(arrivals=0.0, served=0.0, busy_time=0.0, marks=0.0, rtt_samples=0.0,
                       rtt_sum=0.0)
    q_prev = None
    for _ in range(samples):
        s = sim.sample()
        if q_prev is not None:
            dep = s["throughput"] * period
            arr = dep + s["q"] - q_prev
            c["served"] += dep
            c["arrivals"] += arr
            c["busy_time"] += period if s["q"] > 0 and q_prev > 0 else 0.0
            c["marks"] += s["p"] * arr
            c["rtt_samples"] += dep
            c["rtt_sum"] += dep * s["R"]
        q_prev = s["q"]
        rows.append({**s, **c, "flows_seen": s["N"]})
        sim.set_mark_probability(law.update(s["t"], s["q"]))
        sim.advance()
    return rows


def _per_sample(fn, n: int) -> tuple[float, float]:
    """(wall, CPU) microseconds per sample of ``fn()`` over n samples."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return (time.perf_counter() - w0) / n * 1e6, (time.process_time() - c0) / n * 1e6


def time_estimator(rows, with_values: bool) -> tuple[float, float]:
    from aqm_tuner.estimator import NetworkEstimator, NetworkObservation

    est = NetworkEstimator()
    update, obs = est.update, NetworkObservation.from_telemetry

    def loop():
        if with_values:
            for r in rows:
                update(obs(r)).values()
        else:
            for r in rows:
                update(obs(r))
    return _per_sample(loop, len(rows))


def time_pid(rows) -> tuple[float, float]:
    from aqm_pid_controller.registry import make_law

    law = make_law({})
    update, state = law.update, law.state
    pairs = [(r["t"], r["q"]) for r in rows]

    def loop():
        for t, q in pairs:
            update(t, q)
            state()
    return _per_sample(loop, len(rows))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6000)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args(argv)
    rows = telemetry_rows(args.samples)
    runs = {"update": [], "update + values": [], "PID update + state": []}
    for _ in range(args.rounds):
        runs["update"].append(time_estimator(rows, False))
        runs["update + values"].append(time_estimator(rows, True))
        runs["PID update + state"].append(time_pid(rows))
    ratios = [a[1] / b[1] for a, b in zip(runs["update"], runs["PID update + state"])]
    print(f"estimator per telemetry sample, {args.samples} samples x {args.rounds} interleaved rounds "
          f"(load average {os.getloadavg()[0]:.1f})")
    print("| what | CPU best [us] | CPU median [us] | CPU worst [us] | wall median [us] |")
    print("|---|---:|---:|---:|---:|")
    for name, v in runs.items():
        cpu = [c for _, c in v]
        print(f"| {name} | {min(cpu):.1f} | {statistics.median(cpu):.1f} | {max(cpu):.1f} | "
              f"{statistics.median(w for w, _ in v):.1f} |")
    cpu_update = statistics.median(c for _, c in runs["update"])
    print(f"ratio update / PID (CPU) per round: median {statistics.median(ratios):.2f} "
          f"(range {min(ratios):.2f} .. {max(ratios):.2f}); at 100 Hz the median update takes "
          f"{cpu_update / 1e4:.2%} of a core")
    record("estimator update per telemetry sample, CPU (issue 17)", cpu_update, "µs",
           TARGET_US, reference="the PID's update + state per sample (CPU)",
           reference_value=statistics.median(c for _, c in runs["PID update + state"]),
           note=f"ratio {statistics.median(ratios):.2f} ({min(ratios):.2f}..{max(ratios):.2f}); "
                "target: 1 % of a 10 ms sample", bench="estimator")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
