"""The online network estimator on the plants' own output, offline (issue 17, phase 1b).

    nice -n 10 .venv/bin/python scripts/estimator_offline.py [--models fluid,flows,packet]
        [--seeds 1,2,3] [--config config/steps.yaml] [--loop fixed,oracle] [--json FILE]

Runs the in-process closed loop (``aqm_bringup.closed_loop.simulate``: the tuner's design
for the network it is told, the PID, the plant) on the step scenario for each model and
seed, builds from the recorded telemetry the observations the estimator takes
(:class:`aqm_tuner.estimator.NetworkObservation`), runs the estimator over them and
compares N, C, Tp with the truth (the plant's own N, C, Tp columns, used for the
comparison only) 10 s into each segment and over the rest of it.

Loops: ``fixed`` is the tuner's design for the first network all along (what the
scenario's tuner is told); ``oracle`` retunes to the true network at each step (what
an adaptive loop would approach).

The plants do not publish every key of the observation contract yet (docs/tuning.md,
section 17); until phase 2 adds them, this script derives what it can from what the
models expose, without changing them:

- ``served``: the packet model's ``departures`` (frames started: on main it has no byte
  count; issue 18's ``served`` counts bytes over the packet size, which matters where flows
  churn, docs/tuning.md 17.5); fluid and per-flow models: the sum of ``throughput`` x
  sample period (throughput is what left in the last period);
- ``arrivals``: the packet model's counter; otherwise served + drops + (q - q_0);
- ``busy_time``: a sample period counts as busy when the queue was backlogged at both
  ends (q > 0 at t_{k-1} and t_k; packet model: and q_mean > 0), what a queue that
  cannot see its transmitter knows (PIE's departure-rate estimate uses the same idea);
- ``marks``: the packet model's and the per-flow model's counters (per-flow: marks
  delivered to the flows, a round trip after the router set them); the fluid model
  marks the fraction p of its arrivals: p_plant x arrivals of the period;
- ``flows_seen``: the packet model's ``flows_established`` (connections established, what
  a router with connection tracking counts); the fluid and per-flow models' own N, which
  is what a router would count there (every flow sends all the time: W >= 1) -- so the
  counted N is exact on them by construction;
- ``rtt_samples``/``rtt_sum``: the packet model's count and R x the count of each period
  (R is the mean of that period's samples: the senders' RTT samples, taken when an ack
  arrives); fluid and per-flow: one sample per departed packet, the RTT R(s) of a packet
  acknowledged in the period, which entered the queue at s = t - R(s) (R(s) = q(s)/C + Tp
  there, so Tp = R - q/C is exact on them by construction, given C and the alignment).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SEGMENT_OFFSET = 10.0      # the issue's "after 10 s in each segment"


def observations(tr, model: str, period: float):
    """The estimator's observations from a trace's telemetry columns (module docstring)."""
    from aqm_tuner.estimator import NetworkObservation

    q = tr["q"]
    n = q.size
    q_prev = np.concatenate(([q[0]], q[:-1]))
    if model == "packet":
        dep = tr["departures"]
        arr = tr["arrivals"]
        marks = tr["marks"]
        q_mean = tr["q_mean"]
        flows = tr["flows_established"]
        n_rtt = tr["rtt_samples"]
        d_rtt = np.diff(n_rtt, prepend=n_rtt[0])
        rtt_sum = np.cumsum(np.where(d_rtt > 0, tr["R"] * d_rtt, 0.0))
        backlogged = (q > 0) & (q_prev > 0) & (q_mean > 0)
    else:
        thr = tr["throughput"].copy()
        thr[0] = 0.0
        d_dep = thr * period
        dep = np.cumsum(d_dep)
        arr = dep + tr["drops"] + (q - q[0])
        d_arr = np.diff(arr, prepend=arr[0])
        if "marks" in tr:
            marks = tr["marks"]
        else:    # the fluid router marks the fraction p (in force over the period) of its arrivals
            marks = np.cumsum(tr["p_plant"] * d_arr)
        q_mean = np.full(n, math.nan)
        flows = tr["N"]
        n_rtt = dep
        # the RTT of the packets acknowledged in the period (t_{k-1}, t_k]: they entered the
        # queue at s with s + R(s) = the period's middle (solved by iteration on the R column)
        t, R = tr["t"], tr["R"]
        t_mid = t - 0.5 * period
        s = t_mid - np.interp(t_mid, t, R)
        for _ in range(8):
            s = t_mid - np.interp(s, t, R)
        rtt_sum = np.cumsum(d_dep * np.interp(s, t, R))
        backlogged = (q > 0) & (q_prev > 0)
    busy_inc = np.where(backlogged, period, 0.0)
    busy_inc[0] = 0.0
    busy = np.cumsum(busy_inc)
    drops = tr["drops"]
    t = tr["t"]
    return [NetworkObservation(t=float(t[k]), q=float(q[k]), q_mean=float(q_mean[k]),
                               arrivals=float(arr[k]), served=float(dep[k]),
                               busy_time=float(busy[k]), marks=float(marks[k]), drops=float(drops[k]),
                               flows_seen=float(flows[k]), rtt_samples=float(n_rtt[k]),
                               rtt_sum=float(rtt_sum[k]))
            for k in range(n)]


def segments(plant) -> list[tuple[float, float]]:
    """The scenario's segments [start, end) from its step times."""
    times = sorted({0.0, *plant["step_N_times"], *plant["step_C_times"], *plant["step_Tp_times"]})
    return list(zip(times, times[1:] + [float(plant["duration"])]))


def evaluate_run(tr, est, segs):
    """Per segment: the truth, the estimates 10 s in, and their errors over the rest of it."""
    t = tr["t"]
    cols = {name: np.array([getattr(e, name).value for e in est]) for name in
            ("N", "C", "Tp", "N_count", "N_window")}
    low = {name: np.array([getattr(e, name).low for e in est]) for name in ("N_count", "N_window", "C", "Tp")}
    high = {name: np.array([getattr(e, name).high for e in est]) for name in ("N_count", "N_window", "C", "Tp")}
    rows = []
    for a, b in segs:
        k10 = int(np.searchsorted(t, a + SEGMENT_OFFSET - 1e-9))
        rest = (t >= a + SEGMENT_OFFSET - 1e-9) & (t < b - 1e-9)
        truth = {"N": float(tr["N"][k10]), "C": float(tr["C"][k10]), "Tp": float(tr["Tp"][k10])}
        row = {"segment": [a, b], "truth": truth, "at": float(t[k10])}
        for name, true_name in (("N_count", "N"), ("N_window", "N"), ("C", "C"), ("Tp", "Tp")):
            x = cols[name]
            err = x / truth[true_name] - 1.0
            row[name] = {"value": float(x[k10]), "error": float(err[k10]),
                         "median_abs_error": float(np.nanmedian(np.abs(err[rest]))),
                         "max_abs_error": float(np.nanmax(np.abs(err[rest]))),
                         "coverage": float(np.mean((low[name][rest] <= truth[true_name])
                                                   & (truth[true_name] <= high[name][rest])))}
        rows.append(row)
    return rows


def run_one(config_path, model, seed, loop):
    from aqm_bringup.closed_loop import simulate
    from aqm_bringup.stack_config import load_stack_config
    from aqm_tuner.estimator import NetworkEstimator

    cfg = load_stack_config(config_path, [f"aqm_plant.model={model}", f"aqm_plant.seed={seed}"])
    plant = cfg.plant
    retunes = []
    if loop == "oracle":
        for q in ("N", "C", "Tp"):
            for at, v in zip(plant[f"step_{q}_times"], plant[f"step_{q}_values"]):
                retunes.append((at, {q: v}))
        retunes.sort()
    t0 = time.process_time()
    result = simulate(cfg, retunes=retunes)
    sim_cpu = time.process_time() - t0
    tr = result.trace
    obs = observations(tr, model, float(plant["sample_period"]))
    estimator = NetworkEstimator()
    t0 = time.process_time()
    est = [estimator.update(o) for o in obs]
    est_cpu = time.process_time() - t0
    q = tr["q"]
    return {"model": model, "seed": seed, "loop": loop, "samples": len(obs),
            "simulate_cpu_s": sim_cpu, "estimator_cpu_s": est_cpu,
            "estimator_us_per_update": est_cpu / len(obs) * 1e6,
            "q_median_per_segment": [float(np.median(q[(tr["t"] >= a + SEGMENT_OFFSET) & (tr["t"] < b)]))
                                     for a, b in segments(plant)],
            "segments": evaluate_run(tr, est, segments(plant))}


def table(results) -> str:
    """Markdown: estimate vs truth 10 s into each segment, per model and loop (seeds pooled)."""
    lines = ["| model | loop | segment | truth N, C, Tp | N count | N window | C | Tp | max error after 10 s: N count / N window / C / Tp |",
             "|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["model"], r["loop"]) for r in results},
                  key=lambda k: (["fluid", "flows", "packet"].index(k[0]), k[1]))
    for model, loop in keys:
        runs = [r for r in results if r["model"] == model and r["loop"] == loop]
        for i, seg in enumerate(runs[0]["segments"]):
            tr = seg["truth"]

            def cell(name, fmt):
                vals = [r["segments"][i][name]["value"] for r in runs]
                errs = [r["segments"][i][name]["error"] for r in runs]
                lo, hi = f"{min(errs):+.1%}", f"{max(errs):+.1%}"
                return f"{np.mean(vals):{fmt}} ({lo} .. {hi})" if lo != hi else f"{np.mean(vals):{fmt}} ({lo})"

            worst = " / ".join(f"{max(r['segments'][i][n]['max_abs_error'] for r in runs):.1%}"
                               for n in ("N_count", "N_window", "C", "Tp"))
            a, b = seg["segment"]
            lines.append(f"| {model} | {loop} | {a:g}-{b:g} s | {tr['N']:g}, {tr['C']:g}, {tr['Tp']:g} | "
                         f"{cell('N_count', '.1f')} | {cell('N_window', '.1f')} | {cell('C', '.1f')} | "
                         f"{cell('Tp', '.3f')} | {worst} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="fluid,flows,packet")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--loop", default="fixed,oracle")
    ap.add_argument("--config", default=str(ROOT / "config" / "steps.yaml"))
    ap.add_argument("--json", default="")
    ap.add_argument("--table-from", default="", help="only print the table of an earlier --json file")
    args = ap.parse_args(argv)
    if args.table_from:
        from_json(args.table_from)
        return 0
    results = []
    for model in args.models.split(","):
        if model == "packet":
            from aqm_plant import packet_ns3
            if not packet_ns3.available():
                print("packet: ns-3 is not installed (make ns3); skipped", flush=True)
                continue
        for loop in args.loop.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                r = run_one(args.config, model, seed, loop)
                results.append(r)
                print(f"{model} {loop} seed {seed}: simulate {r['simulate_cpu_s']:.1f} CPU s, "
                      f"estimator {r['estimator_us_per_update']:.1f} us/update; median q after 10 s "
                      f"per segment {', '.join(f'{x:.1f}' for x in r['q_median_per_segment'])}",
                      flush=True)
    print()
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


def from_json(path) -> None:
    """Print the table of a --json file again."""
    print(table(json.loads(Path(path).read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
