"""Run every benchmark in bench/ (``make bench``), then print issue 11's figures as one table.

Each ``bench_*.py`` prints its own tables as it runs and records the figures of
issue 11 it measures (:mod:`summary`: value, target, the reference measured in the
same run).  At the end this prints one table of every recorded figure and writes it,
with the machine's description and load, into ``docs/performance.md`` between the
markers ``<!-- bench:begin -->`` and ``<!-- bench:end -->`` (the rest of that file,
the limits and their causes, is written by hand from the profiles).

    scripts/isolated .venv/bin/python bench/run_all.py [--only loop,retune] [--no-docs]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
DOC = HERE.parent / "docs" / "performance.md"
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"
sys.path.insert(0, str(HERE))
from summary import ENV, cpu_model  # noqa: E402


def machine() -> str:
    """CPU model, cores, memory, load average, Python and the ROS middleware."""
    model = cpu_model()
    mem = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kb / 2**20:.1f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    load = "/".join(f"{x:.1f}" for x in os.getloadavg())
    return (f"{model}, {os.cpu_count()} cores{mem}; Python {platform.python_version()}, "
            f"{platform.system()} {platform.release()}; load average {load} (1/5/15 min)")


def fmt(x, unit: str) -> str:
    if x is None:
        return "—"
    if unit == "s":
        return f"{x:.3f} s"
    if unit.startswith("x"):
        return f"{x:.0f}{unit}"
    if unit == "ratio" or unit == "":
        return f"{x:.2f}"
    return f"{x:,.0f} {unit}" if abs(x) >= 100 else f"{x:.1f} {unit}"


def target_text(row) -> str:
    t = row["target"]
    if t is None:
        return "(reported)"
    return f"{'>=' if row['higher_is_better'] else '<='} {fmt(t, row['unit'])}"


def table(rows) -> str:
    lines = ["| figure | measured | target | met | reference (same run) | reference value | note |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        met = {True: "yes", False: "**no**", None: ""}[r["met"]]
        if r["value"] is None:
            met = "skipped"
        ref_unit = r.get("reference_unit") or ("s" if r["unit"].startswith("x") else r["unit"])
        ref = fmt(r["reference_value"], ref_unit) if r["reference_value"] is not None else ""
        lines.append(f"| {r['figure']} | {fmt(r['value'], r['unit'])} | {target_text(r)} | {met} | "
                     f"{r['reference']} | {ref} | {r['note']} |")
    return "\n".join(lines)


def write_doc(text: str) -> None:
    doc = DOC.read_text() if DOC.exists() else f"# Performance\n\n{BEGIN}\n{END}\n"
    if BEGIN not in doc or END not in doc:
        doc += f"\n{BEGIN}\n{END}\n"
    head, rest = doc.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    DOC.write_text(f"{head}{BEGIN}\n{text}\n{END}{tail}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma-separated names (bench_<name>.py) to run")
    ap.add_argument("--no-docs", action="store_true", help="do not write docs/performance.md")
    args = ap.parse_args(argv)
    only = {n.strip() for n in args.only.split(",") if n.strip()}
    scripts = [s for s in sorted(HERE.glob("bench_*.py"))
               if not only or s.stem.removeprefix("bench_") in only]
    fd, rows_path = tempfile.mkstemp(prefix="bench_rows.", suffix=".jsonl")
    os.close(fd)
    # one BLAS thread, as `aqm` and the tests run numpy (two cost a digital design 0.58 s of CPU
    # instead of 0.09 s in bench_tuner's in-process rows)
    env = {**os.environ, ENV: rows_path,
           "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}
    started = datetime.datetime.now(datetime.timezone.utc)
    before = machine()
    status = 0
    failed = []
    for script in scripts:
        print(f"\n### {script.name}", flush=True)
        rc = subprocess.call([sys.executable, str(script)], env=env)
        if rc != 0:
            print(f"{script.name} failed with status {rc}", flush=True)
            failed.append(f"{script.name} (status {rc}: its figures after the failure are missing)")
            status = 1
    rows = [json.loads(line) for line in Path(rows_path).read_text().splitlines() if line.strip()]
    os.unlink(rows_path)
    after = machine()
    text = "\n".join([
        f"Measured {started:%Y-%m-%d %H:%M} UTC by `make bench` "
        f"(`scripts/isolated .venv/bin/python bench/run_all.py`), "
        f"{', '.join(s.name for s in scripts)}.",
        "",
        f"- machine at the start: {before}",
        f"- machine at the end: {after}",
        *([f"- failed: {'; '.join(failed)}"] if failed else []),
        "",
        table(rows),
    ])
    print("\n## issue 11: every figure, its target and its reference (same run)\n")
    print(text, flush=True)
    if not args.no_docs and not only:
        write_doc(text)
        print(f"\nwritten to {DOC}")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
