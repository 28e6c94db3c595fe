#!/usr/bin/env python3
"""Benchmark of the tuner core: every figure of issue 11 next to its target and a reference
measured in the same run.

    .venv/bin/python bench/bench_tuner.py            # full run (about two minutes)
    .venv/bin/python bench/bench_tuner.py --quick    # brute force only down to h = 0.1

Tables (markdown):

1. Design figures: the complete certified design (r1 range, global optimum,
   certificate) for the paper's nominal network, continuous and digital loop;
   the robust design over the paper's box; a retune warm-started from the current
   design (N 50 -> 52); ``aqm design --json`` as a process.  Each with its target
   and a reference measured in the same run: the same design with the r1 range by
   scan and bisection (``r1_range_scan``, the previous algorithm of the range);
   the full search for the retune; ``python -c "import numpy"`` for the process
   (the floor any Python process with numpy pays).  Wall times are medians of
   ``--repeat`` runs; CPU time (``time.process_time``) is printed beside them
   because the machine is shared.
2. The paper's method in the same run: a uniform grid of spacing h in (r0, r1, r2)
   over the certified stable set (membership in the exact polygons, which favours
   the brute force), Psi on the design's screening grid for every point, the best
   1 % (50 to 2000 points) re-evaluated exactly.  The speed-up is the brute force's
   time to get within 1 % (and 0.1 %) of the design's Psi over the design's time; when
   a level is never reached, the finest run's time gives a lower bound (">").
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")      # before numpy: as `aqm` runs the design
import numpy as np  # noqa: E402
from matplotlib.path import Path as MplPath

import aqm_tuner.design as design_module
from aqm_tuner.cost import PsiEvaluator, weights
from aqm_tuner.design import design
from aqm_tuner.linear_model import loop_model
from aqm_tuner.robust import networks_from_box, robust_design
from aqm_tuner.stability import ideal_slice, r1_range_scan

from summary import record

NOMINAL = (50, 300, 0.2, 100)
DIGITAL = {"sample_period": 0.01, "derivative_filter_tc": 0.02}
BOX = ((45, 55), (270, 330), (0.18, 0.22), 100)


def timed(fn, repeat):
    """(median wall, median CPU, last result) of ``repeat`` calls after one warm-up."""
    fn()
    walls, cpus, res = [], [], None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        res = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus), res


def with_scan_range(fn):
    """Run ``fn`` with the design's r1 range computed by scan and bisection."""
    def run():
        original = design_module.r1_range
        design_module.r1_range = r1_range_scan
        try:
            return fn()
        finally:
            design_module.r1_range = original
    return run


def process_wall(cmd, repeat):
    env = {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}
    walls = []
    for _ in range(repeat):
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, env=env)
        walls.append(time.perf_counter() - t)
    return statistics.median(walls)


def brute_force(h, r1_lim):
    """Paper-style grid search at spacing h; returns (points, wall [s], CPU [s], best exact Psi)."""
    rerank = 2000
    t0, c0 = time.perf_counter(), time.process_time()
    m = loop_model(*NOMINAL)
    ev = PsiEvaluator(m, weights(), gain_box=(20.0, 8.0, 6.0))
    lo, hi = r1_lim
    cand_x, cand_v = [], []
    n = 0
    for r1 in np.arange(lo + h / 2, hi, h):
        sl = ideal_slice(m, float(r1))
        if not sl.cells:
            continue
        c = sl.cells[0]
        gx, gy = np.meshgrid(np.arange(c[:, 0].min() + h / 2, c[:, 0].max(), h),
                             np.arange(h / 2, c[:, 1].max(), h))
        P = np.column_stack([gx.ravel(), gy.ravel()])
        P = P[MplPath(c).contains_points(P)]
        if not len(P):
            continue
        X = np.column_stack([P[:, 1], np.full(len(P), r1), P[:, 0]])
        n += len(X)
        for k in range(0, len(X), 4000):
            v = ev.psi_grid(X[k:k + 4000])
            keep = np.argsort(v)[:rerank]
            cand_x.append(X[k:k + 4000][keep])
            cand_v.append(v[keep])
    X = np.vstack(cand_x)
    v = np.concatenate(cand_v)
    top = np.argsort(v)[:max(50, min(rerank, n // 100))]
    best = min(ev.evaluate(x).psi for x in X[top])
    return n, time.perf_counter() - t0, time.process_time() - c0, best


def row(label, target, wall, cpu, ref_label, ref_wall, ref_cpu, extra=""):
    ratio = f"{ref_wall / wall:.1f}x" if wall > 0 and ref_wall else ""
    ok = "yes" if (target is None or wall <= target) else "no"
    tgt = f"<= {target:g}" if target is not None else ""
    print(f"| {label} | {tgt} | {wall:.3f} | {cpu:.3f} | {ok} | {ref_label} | "
          f"{ref_wall:.3f} | {ref_cpu:.3f} | {ratio} | {extra} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=9, help="runs per figure (median)")
    ap.add_argument("--quick", action="store_true", help="brute force down to h = 0.1 only")
    args = ap.parse_args(argv)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f} at the start; Python {platform.python_version()}, "
          f"numpy {np.__version__}, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}\n")
    print("## Design figures (issue 11), medians of", args.repeat, "runs\n")
    print("| figure | target [s] | wall [s] | CPU [s] | met | reference (same run) | "
          "ref. wall [s] | ref. CPU [s] | ref./figure | result |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    nominal = None
    for label, kw in (("complete design, continuous PID", {}),
                      ("complete design, digital PID T = 0.01 s, Tf = 0.02 s", DIGITAL)):
        run = lambda kw=kw: design(*NOMINAL, **kw)            # noqa: E731
        wall, cpu, res = timed(run, args.repeat)
        rwall, rcpu, rres = timed(with_scan_range(run), max(3, args.repeat // 3))
        if nominal is None:
            nominal, nominal_time, nominal_cpu = res, wall, cpu
        row(label, 0.1, wall, cpu, "r1 range by scan and bisection", rwall, rcpu,
            f"Psi {res.psi:.8f} (reference {rres.psi:.8f}), abscissa {res.spectral_abscissa:.4f}")
        record(label + " (median wall)", wall, "s", 0.1, reference="r1 range by scan and bisection",
               reference_value=rwall, note=f"CPU {cpu:.3f} s; Psi {res.psi:.8f}", bench="tuner")
    nets = networks_from_box(*BOX)
    wall, cpu, rob = timed(lambda: robust_design(nets), max(3, args.repeat // 3))
    one = timed(lambda: design(*NOMINAL), 3)
    row("robust design, 8 vertices N 45..55, C 270..330, Tp 0.18..0.22", 0.5, wall, cpu,
        "one nominal design", one[0], one[1], f"worst-case Psi {rob.worst_psi:.6f}")
    record("robust design over the seed's box (8 vertices)", wall, "s", 0.5,
           reference="one nominal design", reference_value=one[0],
           note=f"CPU {cpu:.3f} s; worst-case Psi {rob.worst_psi:.6f}", bench="tuner")
    for label, kw in (("retune N 50 -> 52, warm start, continuous", {}),
                      ("retune N 50 -> 52, warm start, digital", DIGITAL)):
        current = design(*NOMINAL, **kw).to_dict()
        wall, cpu, warm = timed(lambda kw=kw: design(52, 300, 0.2, 100, previous=current, **kw),
                                args.repeat)
        fwall, fcpu, full = timed(lambda kw=kw: design(52, 300, 0.2, 100, **kw),
                                  max(3, args.repeat // 3))
        row(label, None, wall, cpu, "full search", fwall, fcpu,
            f"Psi {warm.psi:.10f} (full {full.psi:.10f}), warm start {warm.search.warm_start}")
        record(label + " (in-process design)", wall, "s", None, reference="full search",
               reference_value=fwall, note=f"Psi {warm.psi:.10f} (full {full.psi:.10f})",
               bench="tuner")
    exe = Path(sys.executable).with_name("aqm")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "aqm_bringup.cli"]
    # interleaved: each run of the command next to a run of the reference (issue 19)
    pw, nw = [], []
    for _ in range(max(5, args.repeat // 2)):
        pw.append(process_wall(cmd + ["design", "--json"], 1))
        nw.append(process_wall([sys.executable, "-c", "import numpy"], 1))
    pwall, nwall = statistics.median(pw), statistics.median(nw)
    row("`aqm design --json` as a process", 0.3, pwall, float("nan"),
        "`python -c 'import numpy'`", nwall, float("nan"), "")
    record("`aqm design --json` as a process", pwall, "s", 0.3,
           reference="`python -c 'import numpy'`", reference_value=nwall, bench="tuner",
           note=f"median of {len(pw)} runs interleaved with the reference ({min(pw):.3f}-{max(pw):.3f} s; "
                f"reference {min(nw):.3f}-{max(nw):.3f} s)")
    md_wall, md_cpu, md = timed(lambda: design_module.max_decay(loop_model(*NOMINAL)), args.repeat)
    dwall, dcpu, dec = timed(lambda: design(*NOMINAL, decay=1.0), 3)
    row("max_decay (part of every design)", None, md_wall, md_cpu, "", 0.0, 0.0,
        f"{md.sigma:.6f} 1/s ({md.method})")
    row("decay design, sigma = 1 1/s", None, dwall, dcpu, "", 0.0, 0.0,
        f"Psi {dec.psi:.6f}, abscissa {dec.spectral_abscissa:.6f}")

    print("\n## Brute-force grid search (the paper's method) in the same run\n")
    print(f"design: Psi = {nominal.psi:.10f} in {nominal_time:.3f} s wall, {nominal_cpu:.3f} s CPU "
          f"(medians)\n")
    print("| spacing h | grid points | wall [s] | CPU [s] | best exact Psi | gap to design | "
          "design faster (wall) | design faster (CPU) |")
    print("|---|---|---|---|---|---|---|---|")
    levels = [0.4, 0.2, 0.1] if args.quick else [0.4, 0.2, 0.1, 0.05]
    reached = {1e-2: None, 1e-3: None}
    last = (0.0, 0.0)
    for h in levels:
        n, sec, cpu, best = brute_force(h, nominal.r1_range)
        gap = best / nominal.psi - 1
        last = (sec, cpu)
        for tol in reached:
            if reached[tol] is None and gap <= tol:
                reached[tol] = (sec, cpu)
        print(f"| {h:g} | {n} | {sec:.2f} | {cpu:.2f} | {best:.6f} | {gap:.2e} | "
              f"{sec / nominal_time:.1f}x | {cpu / nominal_cpu:.1f}x |")
    print()
    for tol, got in reached.items():
        if got is not None:
            record(f"design vs brute-force grid, within {tol:.1%} of Psi (speed-up)",
                   got[0] / nominal_time, "x", None, higher_is_better=True,
                   reference="brute-force grid time [s]", reference_value=got[0],
                   note=f"design {nominal_time:.3f} s", bench="tuner")
            print(f"- within {tol:.1%} of the design's Psi: brute force {got[0]:.2f} s wall "
                  f"({got[1]:.2f} s CPU), design {nominal_time:.3f} s ({nominal_cpu:.3f} s): "
                  f"**{got[0] / nominal_time:.0f}x ({got[1] / nominal_cpu:.0f}x CPU) faster at "
                  f"equal accuracy**")
        else:
            record(f"design vs brute-force grid, within {tol:.1%} of Psi (speed-up)",
                   last[0] / nominal_time, "x (lower bound)", None, higher_is_better=True,
                   reference="finest grid time [s], level not reached", reference_value=last[0],
                   note=f"design {nominal_time:.3f} s", bench="tuner")
            print(f"- within {tol:.1%}: not reached by the finest grid ({last[0]:.1f} s wall, "
                  f"{last[1]:.1f} s CPU): **> {last[0] / nominal_time:.0f}x "
                  f"(> {last[1] / nominal_cpu:.0f}x CPU) faster**")
    starts = nominal.search.starts
    print(f"- the design's {len(starts)} starts end at Psi "
          + ", ".join(f"{s.psi:.10f}" + (" (joined the first)" if s.joined else "") for s in starts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
