"""The shipped digital design's speed, this tree against another commit's, side by side.

``aqm design --sample-period 0.01 --derivative-filter-tc 0.05`` (the shipped
configuration: T = 0.01 s, Tf = 0.05 s) run in-process, its own ``seconds`` (the
design's wall time as the result reports it) and the CPU time of the call.  Each
round runs one worker process per tree, in an order that rotates from round to round,
and each worker does ``--n`` designs after a warm-up; the figure is the median over
all designs of a tree, with the spread of the per-round medians.  The reference tree
is ``git archive REF`` of this repository (``src/``) in a temporary directory; both
must give the same optimum (Psi and the gains) to 1e-9.

    scripts/isolated .venv/bin/python bench/bench_design_speed.py [--ref 7692ae1] [--rounds 5] [--n 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from summary import record  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ARGS = ["design", "--sample-period", "0.01", "--derivative-filter-tc", "0.05", "--json"]
PACKAGES = ("aqm_common", "aqm_plant", "aqm_pid_controller", "aqm_tuner", "aqm_bringup")
TARGET = 0.1

WORKER = r"""
import contextlib, io, json, sys, time
src = sys.argv[1]
for p in %r:
    sys.path.insert(0, f"{src}/{p}")
from aqm_bringup import cli
n, args = int(sys.argv[2]), json.loads(sys.argv[3])
out = []
for i in range(n + 1):
    buf = io.StringIO()
    c0 = time.process_time()
    with contextlib.redirect_stdout(buf):
        cli.main(args)
    cpu = time.process_time() - c0
    d = json.loads(buf.getvalue())
    if i:                               # the first: warm-up (imports, caches)
        out.append({"seconds": d["seconds"], "cpu": cpu, "psi": d["psi"], "r": d["r"]})
print(json.dumps(out))
""" % (PACKAGES,)


def worker(src: Path, n: int) -> list[dict]:
    got = subprocess.run([sys.executable, "-c", WORKER, str(src), str(n), json.dumps(ARGS)],
                         capture_output=True, text=True, check=True)
    return json.loads(got.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="7692ae1", help="the reference commit (default: main at issue 19)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--n", type=int, default=5, help="designs per worker")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_design."))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.ref, "src"], capture_output=True,
                             check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
    trees = {"this tree": ROOT / "src", f"{args.ref}": tmp / "src"}
    got: dict[str, list[list[dict]]] = {k: [] for k in trees}
    names = list(trees)
    for r in range(args.rounds):
        for name in names[r % 2:] + names[:r % 2]:
            got[name].append(worker(trees[name], args.n))
    ours, ref = got["this tree"], got[args.ref]
    psi = {k: v[0][0]["psi"] for k, v in got.items()}
    dpsi = abs(psi["this tree"] - psi[args.ref])
    dr = max(abs(ours[0][0]["r"][k] - ref[0][0]["r"][k]) for k in ("r0", "r1", "r2"))

    def summary(rounds):
        allv = [d["seconds"] for rd in rounds for d in rd]
        per = [statistics.median(d["seconds"] for d in rd) for rd in rounds]
        cpu = statistics.median(d["cpu"] for rd in rounds for d in rd)
        return statistics.median(allv), min(per), max(per), cpu

    s_ours, s_ref = summary(ours), summary(ref)
    ratios = [statistics.median(d["seconds"] for d in a) / statistics.median(d["seconds"] for d in b)
              for a, b in zip(ours, ref)]
    load = "/".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"`aqm {' '.join(ARGS)}` in-process, its own seconds; {args.rounds} interleaved rounds x "
          f"{args.n} designs; load average {load} at the end")
    for name, s in (("this tree", s_ours), (args.ref, s_ref)):
        print(f"  {name}: median {s[0]:.4f} s (round medians {s[1]:.4f}-{s[2]:.4f} s), CPU {s[3]:.4f} s")
    print(f"  this tree / {args.ref}: {statistics.median(ratios):.2f} "
          f"({min(ratios):.2f}-{max(ratios):.2f} over the rounds); |dPsi| = {dpsi:.1e}, max |dr| = {dr:.1e}")
    record("digital design T = 0.01 s, Tf = 0.05 s (shipped), median of its own seconds", s_ours[0], "s",
           TARGET, reference=f"the same design by {args.ref} (main before issue 19), same run",
           reference_value=s_ref[0],
           note=f"{args.rounds} interleaved rounds x {args.n}; round medians {s_ours[1]:.3f}-{s_ours[2]:.3f} s "
                f"(reference {s_ref[1]:.3f}-{s_ref[2]:.3f} s); ratio {statistics.median(ratios):.2f}; "
                f"CPU {s_ours[3]:.3f} s; |dPsi| {dpsi:.0e}", bench="design_speed")
    if dpsi > 1e-9 or dr > 1e-9 * max(1.0, abs(ours[0][0]["r"]["r1"])):
        print("  DIFFERENT OPTIMUM", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
