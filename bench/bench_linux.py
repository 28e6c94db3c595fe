"""The Linux plant over ROS: ``aqm run --model linux`` repeated, each run checked (issue 20).

    scripts/isolated .venv/bin/python bench/bench_linux.py --runs 5 --tcp reno --duration 100

Each run is ``aqm run --model linux --real-time-factor 1`` on the shipped paper example (the
tuner designs for (50, 300, 0.2), the plant is (40, 250, 0.3)); its recording is read back
and summarised: the service rate while the queue is backlogged (departures per second over
the sample periods that start and end with a queue), the data plane's tick lateness and the
node's read lateness (p50 / p99 / max), the departure lateness, lost slots, samples and
answers recorded, the median queue after 20 s, the time p spent at 1 after 20 s (a lock: p
at 1 for more than 5 s in a row), and the load average before and after the run.  Wall
times are real time here by construction; the timing figures are what the machine gave.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def summarise(trace, *, q0: float, C: float, period: float, transient: float = 20.0) -> dict:
    """The figures of one run from its trace (:func:`aqm_bringup.trace.trace_from_mcap`)."""
    t = np.asarray(trace["t"], float)
    q = np.asarray(trace["q"], float)
    dep = np.asarray(trace["departures"], float)
    busy = (q[:-1] > 0) & (q[1:] > 0)                       # backlogged over [t_k, t_k+1]
    served = np.diff(dep)[busy]
    rate = float(served.sum() / (busy.sum() * period)) if busy.any() else math.nan
    after = t >= transient
    p = np.asarray(trace["p"], float)
    at_one = (p >= 1.0) & after
    longest = run = 0
    for x in at_one:
        run = run + 1 if x else 0
        longest = max(longest, run)
    pct = lambda k: [float(np.percentile(trace[k], x)) for x in (50, 99)] + [float(np.max(trace[k]))]  # noqa: E731
    return {"samples": len(t), "answers": int(np.count_nonzero(np.isfinite(p))),
            "service_rate": rate, "service_rate_error": rate / C - 1.0,
            "utilisation_backlogged": float(np.mean(np.asarray(trace["utilisation"], float)[1:][busy])),
            "tick_lateness": pct("tick_lateness"), "read_lateness": pct("read_lateness"),
            "service_lateness_max": pct("service_lateness_max"),
            "lost_slots": float(trace["lost_slots"][-1]), "samples_lost": float(trace["samples_lost"][-1]),
            "dataplane_realtime": float(trace["dataplane_realtime"][-1]),
            "q_median_after": float(np.median(q[after])), "q_median_error": float(np.median(q[after]) / q0 - 1.0),
            "q_p5_p95_after": [float(np.percentile(q[after], 5)), float(np.percentile(q[after], 95))],
            "p_at_1_seconds_after": float(at_one.sum() * period), "p_at_1_longest_s": longest * period,
            "lock": bool(longest * period > 5.0),
            "W_mean_after": float(np.mean(np.asarray(trace["W"], float)[after])),
            "marks": float(trace["marks"][-1]), "ecn_reductions": float(trace["ecn_reductions"][-1]),
            "timeouts": float(trace["timeouts"][-1])}


def one_run(out: Path, tcp: str, duration: float, extra: list[str]) -> dict:
    from aqm_bringup.trace import trace_from_mcap

    load0 = os.getloadavg()
    start = time.monotonic()
    cmd = [str(ROOT / ".venv/bin/aqm"), "run", "--model", "linux", "--real-time-factor", "1",
           "--duration", repr(duration), "--set", f"aqm_plant.linux_tcp={tcp}", "--no-plot", "--json",
           "--out", str(out), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.monotonic() - start
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-3:], "wall": wall}
    doc = json.loads(proc.stdout)
    trace = trace_from_mcap(out / "run.mcap")
    s = summarise(trace, q0=float(doc["q_ref"]), C=250.0, period=0.01)
    s.update({"wall": wall, "load_before": load0, "load_after": os.getloadavg(),
              "expected_samples": int(round(duration / 0.01)), "median_q_metric": doc["metrics"]["q_p50"]})
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--tcp", default="reno")
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--out", default=None, help="keep the runs here (default: a temporary directory)")
    ap.add_argument("--json", metavar="FILE", help="write every run's figures to FILE")
    ap.add_argument("extra", nargs="*", help="more `aqm run` arguments (after --)")
    args = ap.parse_args()
    base = Path(args.out or tempfile.mkdtemp(prefix="bench-linux."))
    results = []
    for i in range(args.runs):
        r = one_run(base / f"{args.tcp}-{i + 1}", args.tcp, args.duration, args.extra)
        results.append(r)
        if "error" in r:
            print(f"run {i + 1}: FAILED {r['error']}", flush=True)
            continue
        print(f"run {i + 1} ({args.tcp}): samples {r['samples']}/{r['expected_samples']}, answers {r['answers']}, "
              f"service rate {r['service_rate']:.2f}/s ({100 * r['service_rate_error']:+.2f} %), tick lateness "
              f"p50/p99/max {' / '.join(f'{1e6 * x:.0f}' for x in r['tick_lateness'])} us, read lateness "
              f"{' / '.join(f'{1e3 * x:.2f}' for x in r['read_lateness'])} ms, departure lateness max p99 "
              f"{1e6 * r['service_lateness_max'][1]:.0f} us, lost slots {r['lost_slots']:.0f}, median q after 20 s "
              f"{r['q_median_after']:.1f} ({100 * r['q_median_error']:+.1f} %), p5/p95 "
              f"{r['q_p5_p95_after'][0]:.0f}/{r['q_p5_p95_after'][1]:.0f}, W {r['W_mean_after']:.2f}, p at 1 after "
              f"20 s {r['p_at_1_seconds_after']:.2f} s (lock: {r['lock']}), marks {r['marks']:.0f}, reductions "
              f"{r['ecn_reductions']:.0f}, timeouts {r['timeouts']:.0f}, SCHED_FIFO {r['dataplane_realtime']:.0f}, "
              f"load {r['load_before'][0]:.2f} -> {r['load_after'][0]:.2f}, wall {r['wall']:.0f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0 if all("error" not in r for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
