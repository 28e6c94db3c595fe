"""The self-tuning loop's part of the report (issue 17): the step scenario's per-segment
tables, the estimates against the truth, and the issue's criteria on both scenarios.

Made from a :class:`aqm_bringup.compare_defs.CompareResult` only (the keys of
:func:`aqm_bringup.loop_cells.segment_metrics` in its rows, the segments in its
``scenarios``), like the rest of :mod:`aqm_bringup.compare_report`, which calls
:func:`steps_section` for a ``steps`` case and :func:`robustness_section` for a robustness one.
"""

from __future__ import annotations

import math
from typing import Sequence

from aqm_common.text import fmt

from .compare_defs import ENTRIES, SEGMENT_OFFSET, CompareResult

__all__ = ["segment_names", "segments_table", "adaptive_entries", "estimates_table", "steps_checks",
           "robustness_checks", "plot_steps", "adaptive_lines", "steps_section", "robustness_section", "FIXED",
           "ROBUST", "ADAPTIVE"]

#: the entries the issue's criteria compare: the self-tuning loop, the design for the network
#: the controller knows, the robust design over the case's box
ADAPTIVE, FIXED, ROBUST = "adaptive", "optimum", "robust"
_QUANTITIES = ("N", "C", "Tp")
_PLANT_NAMES = {"fluid": "fluid", "flows": "per-flow", "packet": "packet-level"}


def _md(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(out + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def _mean(res: CompareResult, case: str, entry: str, plant: str, key: str) -> float:
    r = res.row(case, entry, plant)
    s = None if r is None else r.metrics.get(key)
    return math.nan if s is None or s.finite == 0 else s.mean


def _segments(res: CompareResult, case: str) -> list[list[float]]:
    """``[t0, t1, N, C, Tp]`` of each segment with metrics (the ones of the run's duration)."""
    segs = res.scenarios.get(case, {}).get("segments", [])
    keys = {k for r in res.rows if r.case == case for k in r.metrics}
    return [s for i, s in enumerate(segs) if f"seg{i}_q_p50" in keys]


def segment_names(res: CompareResult, case: str = "steps") -> list[str]:
    """``"60–120 s: N = 60"``: each segment's span and what changed at its start."""
    segs, out = _segments(res, case), []
    for i, (t0, t1, *net) in enumerate(segs):
        if i == 0:
            what = "(" + ", ".join(fmt(x, "g") for x in net) + ")"
        else:
            what = ", ".join(f"{q} = {fmt(x, 'g')}" for q, x, y in zip(_QUANTITIES, net, segs[i - 1][2:])
                             if x != y) or "no change"
        out.append(f"{fmt(t0, 'g')}–{fmt(t1, 'g')} s: {what}")
    return out


def _width(res: CompareResult, case: str, entry: str, plant: str, i: int) -> float:
    return _mean(res, case, entry, plant, f"seg{i}_q_p95") - _mean(res, case, entry, plant, f"seg{i}_q_p5")


def segments_table(res: CompareResult, case: str = "steps") -> str:
    """The queue per segment, from SEGMENT_OFFSET s after each step: median [p5, p95] and the
    p5–p95 width w (means over the seeds), per plant and controller."""
    names = segment_names(res, case)
    rows = []
    for plant in res.plants:
        for e in res.entries:
            if res.row(case, e, plant) is None:
                continue
            cells = [plant, ENTRIES[e].label]
            for i in range(len(names)):
                p5, p50, p95 = (_mean(res, case, e, plant, f"seg{i}_q_p{k}") for k in (5, 50, 95))
                cells.append(f"{fmt(p50, '.4g')} [{fmt(p5, '.4g')}, {fmt(p95, '.4g')}] w {fmt(p95 - p5, '.3g')}")
            rows.append(cells)
    return _md(["plant", "controller"] + names, rows)


def adaptive_entries(res: CompareResult, case: str) -> list[str]:
    """The self-tuning entries (``Entry.adapt``) with rows in ``case``."""
    return [e for e in res.entries if ENTRIES[e].adapt and any(res.row(case, e, p) for p in res.plants)]


def estimates_table(res: CompareResult, case: str = "steps", entry: str = ADAPTIVE) -> str:
    """A self-tuning loop's (``entry``) estimates against the truth per segment and plant: the median from
    SEGMENT_OFFSET s after the step to the segment's end (mean over the seeds), and the largest
    relative error there in any seed, for N (the counted flows, the one the tuner uses), C, Tp
    and the window equation's N (the classic alternative)."""
    segs, names = _segments(res, case), segment_names(res, case)
    rows = []
    for plant in res.plants:
        r = res.row(case, entry, plant)
        if r is None:
            continue
        for i, (name, seg) in enumerate(zip(names, segs)):
            cells = [plant, name, "/".join(fmt(x, "g") for x in seg[2:])]
            for q in ("N", "C", "Tp", "N_window"):
                med, err = r.metrics.get(f"seg{i}_est_{q}"), r.metrics.get(f"seg{i}_est_{q}_err")
                cells.append("-" if med is None or med.finite == 0 else
                             f"{fmt(med.mean, '.4g')} (max {100 * err.max:.1f} %)")
            rows.append(cells)
    return _md(["plant", "segment", "truth N/C/Tp", "N̂ counted", "Ĉ", "T̂p", "N̂ window equation"], rows)


def steps_checks(res: CompareResult, case: str = "steps",
                 entry: str = ADAPTIVE) -> list[tuple[str, str, bool, str]]:
    """Issue 17's criteria on the step scenario for a self-tuning ``entry``, per plant:
    ``(plant, criterion, met, where it fails)``."""
    segs, names = _segments(res, case), segment_names(res, case)
    out = []
    for plant in res.plants:
        r = res.row(case, entry, plant)
        if r is None:
            continue
        q0 = res.networks.get(case, {}).get("nominal", [math.nan] * 4)[3]
        med = [_mean(res, case, entry, plant, f"seg{i}_q_p50") for i in range(len(segs))]
        bad = [f"{n}: {fmt(m, '.4g')}" for n, m in zip(names, med) if not abs(m - q0) <= 0.05 * q0]
        out.append((plant, f"median q within ±5 % of q0 = {fmt(q0, 'g')} in every segment", not bad,
                    "; ".join(bad)))
        for other in (FIXED, ROBUST):
            if res.row(case, other, plant) is None:
                continue
            bad = [f"{n}: w {fmt(a, '.3g')} vs {fmt(b, '.3g')}" for n, a, b in
                   ((n, _width(res, case, entry, plant, i), _width(res, case, other, plant, i))
                    for i, n in enumerate(names)) if not a < b]
            out.append((plant, f"p5–p95 narrower than `{other}`'s in every segment", not bad, "; ".join(bad)))
        for q in _QUANTITIES:
            errs = [(n, r.metrics[f"seg{i}_est_{q}_err"].max) for i, n in enumerate(names)
                    if f"seg{i}_est_{q}_err" in r.metrics]
            bad = [f"{n}: {100 * e:.1f} %" for n, e in errs if not e <= 0.10]
            out.append((plant, f"{q} estimate within 10 % of the truth after {SEGMENT_OFFSET:g} s in "
                        "every segment", bool(errs) and not bad, "; ".join(bad) if errs else "no estimate"))
    return out


def robustness_checks(res: CompareResult, case: str, entry: str = ADAPTIVE) -> list[tuple[str, str, bool, str]]:
    """Issue 17's criterion on a robustness case for a self-tuning ``entry``, per plant: its ISE
    after the transient and its p5–p95 below those of the design for the known network
    (``optimum``)."""
    out = []
    for plant in res.plants:
        if res.row(case, entry, plant) is None or res.row(case, FIXED, plant) is None:
            continue
        for key, text in (("ise_after", "ISE after the transient"), (None, "p5–p95 of q")):
            if key is None:
                a, b = (_mean(res, case, e, plant, "q_p95") - _mean(res, case, e, plant, "q_p5")
                        for e in (entry, FIXED))
            else:
                a, b = (_mean(res, case, e, plant, key) for e in (entry, FIXED))
            out.append((plant, f"{text} below `{FIXED}`'s", a < b, f"{fmt(a, '.4g')} vs {fmt(b, '.4g')}"))
    return out


def adaptive_lines(checks: Sequence[tuple[str, str, bool, str]]) -> list[str]:
    """The criteria as markdown list items."""
    return [f"- {plant}: {text}: **{'met' if ok else 'not met'}**" + ("" if ok or not why else f" ({why})")
            for plant, text, ok, why in checks]


def steps_section(res: CompareResult, case: str = "steps") -> list[str]:
    """The step scenario's tables and the criteria checked for each self-tuning entry (markdown
    lines)."""
    out = [f"Per segment, from {SEGMENT_OFFSET:g} s after each step to the next (mean over the seeds "
           "of each run's percentiles; w = p95 − p5):", "", segments_table(res, case), ""]
    for e in adaptive_entries(res, case):
        label = f"`{e}` ({ENTRIES[e].label})"
        out += [f"The estimates of {label} against the truth (median over the segment from "
                f"{SEGMENT_OFFSET:g} s after its step, mean over the seeds; max: the largest error "
                "there in any seed):", "", estimates_table(res, case, e), ""]
        out += [f"Issue 17's criteria for {label}:", ""] + adaptive_lines(steps_checks(res, case, e)) + [""]
    return out


def robustness_section(res: CompareResult, case: str) -> list[str]:
    """The robustness criteria for each self-tuning entry (markdown lines; none without one)."""
    out = []
    for e in adaptive_entries(res, case):
        checks = robustness_checks(res, case, e)
        if checks:
            out += [f"Issue 17's criteria for `{e}` ({ENTRIES[e].label}), against the design for the "
                    "network the controller knows:", ""] + adaptive_lines(checks) + [""]
    return out


def plot_steps(res: CompareResult, case: str, path) -> bool:
    """The step scenario's figure (one PNG at ``path``): per plant the queue of each controller
    (first seed) and, below, the first self-tuning entry's estimates N̂, Ĉ, T̂p over the truth.  False
    when no trace of the case is in ``res``."""
    import numpy as np

    from .loop_figures import _pyplot

    seed = res.seeds[0]
    plants = [p for p in res.plants if any((case, e, p, seed) in res.traces for e in res.entries)]
    if not plants:
        return False
    plt = _pyplot()
    segs = res.scenarios.get(case, {}).get("segments", [])
    fig, axes = plt.subplots(4, len(plants), figsize=(6.5 * len(plants), 9.5), squeeze=False, sharex=True)
    for j, plant in enumerate(plants):
        ax = axes[0, j]
        for k, e in enumerate(res.entries):
            tr = res.traces.get((case, e, plant, seed))
            if tr:
                ax.plot(tr["t"], tr["q"], lw=0.8, color=f"C{k}", label=ENTRIES[e].label)
        ax.axhline(res.networks.get(case, {}).get("nominal", [0, 0, 0, 100.0])[3], color="k", ls=":", lw=0.8)
        ax.set_ylim(0, 300)
        ax.set_title(f"{_PLANT_NAMES.get(plant, plant)} plant (seed {seed})")
        ax.set_ylabel("q [packets]")
        ax.legend(fontsize=7, loc="upper right")
        tr = next((res.traces[(case, e, plant, seed)] for e in adaptive_entries(res, case)
                   if (case, e, plant, seed) in res.traces), {})
        for i, (q, unit) in enumerate((("N", "flows"), ("C", "packets/s"), ("Tp", "s"))):
            ax = axes[i + 1, j]
            if segs:
                ax.step([s[0] for s in segs] + [segs[-1][1]], [s[2 + i] for s in segs] + [segs[-1][2 + i]],
                        where="post", color="k", lw=0.8, label="truth")
            if "est." + q in tr:
                ax.plot(tr["t"], np.asarray(tr["est." + q], dtype=float), lw=0.8, color="C3",
                        label="adaptive's estimate")
            ax.set_ylabel(f"{q} [{unit}]")
            ax.legend(fontsize=7, loc="lower right")
        axes[-1, j].set_xlabel("time [s]")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    fig.suptitle("the step scenario (issue 17): the queue and the self-tuning loop's estimates")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True
