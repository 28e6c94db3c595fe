"""The rows of ``make bench``'s one table (issue 11): each benchmark records its figures here.

A benchmark calls :func:`record` for every figure of issue 11 it measures, with its
target and the reference measured in the same run.  When ``AQM_BENCH_SUMMARY`` names a
file (``bench/run_all.py`` sets it), each row is appended to it as one JSON line;
otherwise :func:`record` does nothing, so every benchmark still runs on its own.
"""

from __future__ import annotations

import json
import math
import os

#: the environment variable naming the JSON-lines file of the rows
ENV = "AQM_BENCH_SUMMARY"


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (else the platform's processor name)."""
    import platform
    from pathlib import Path

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def record(figure: str, value: float, unit: str, target: float | None = None, *,
           higher_is_better: bool = False, reference: str = "",
           reference_value: float | None = None, reference_unit: str | None = None, note: str = "",
           bench: str = "") -> None:
    """Append one figure: ``value`` [``unit``], its target (None: reported only) and the
    reference measured in the same run (``reference_value`` in the same unit, or None).
    ``reference_unit``: the reference's unit when it is not ``unit``.
    ``higher_is_better``: the target is a minimum (rates), else a maximum (times)."""
    path = os.environ.get(ENV)
    if not path:
        return
    def finite(x):
        return x if isinstance(x, (int, float)) and math.isfinite(x) else None

    value, reference_value = finite(value), finite(reference_value)
    met = None
    if target is not None and value is not None and math.isfinite(value):
        met = value >= target if higher_is_better else value <= target
    row = {"figure": figure, "value": value, "unit": unit, "target": target,
           "higher_is_better": higher_is_better, "met": met, "reference": reference,
           "reference_value": reference_value, "reference_unit": reference_unit, "note": note, "bench": bench}
    with open(path, "a") as fh:
        fh.write(json.dumps(row, allow_nan=False, default=str) + "\n")
