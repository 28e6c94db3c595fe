"""``aqm validate``: the three plant models side by side, packet-level TCP as the reference.

Cases (:data:`CASES`: networks (N, C, Tp, q0), the plant running the network the
controller is designed for) x laws (``red``, ``red_wait``, ``pie``, ``pid``: RED and
PIE set for the case as ``aqm compare`` sets them, RED also with ns-3's ``wait``
spacing of its marks, the tuner's certified optimum designed for the case) x plant
models (``packet`` where ns-3 is installed, ``fluid``, ``flows``, and ``native``:
the packet plant's network with ns-3's own queue disc for the law instead of the
controller, :mod:`aqm_bringup.native`, for RED and PIE) x seeds.  The design cells are
``aqm compare``'s (:func:`aqm_bringup.compare.design_cell`); the loop cell :func:`validate_cell` runs
the in-process closed loop (:func:`aqm_bringup.loop_cells.plant_loop`) and
summarises the run after the transient (t >= ``transient`` s): mean queue, queue
standard deviation, congestion-signal rate (marks + drops per arriving packet,
:func:`aqm_bringup.loop_cells.run_metrics`) and mean window.  Every cell goes
through :func:`aqm_bringup.runner.run_cells` (local processes or Dask, cached in
``--out``).  The table gives each model's mean over the seeds and the relative
error of the fluid and per-flow models against the packet-level plant;
``--doc`` writes it, with the figures and the discussion, to docs/validation.md.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
from aqm_common.params import ParameterError
from aqm_common.text import fmt

__all__ = ["CASES", "LAWS", "MODELS", "METRICS", "validate_cell", "ValidationResult", "validate",
           "table_rows", "add_arguments", "run"]

VALIDATE_CELL = "aqm_bringup.validate:validate_cell"

#: name -> (N [flows], C [packets/s], Tp [s], q0 [packets])
CASES: dict[str, tuple[float, float, float, float]] = {
    "n40": (40.0, 250.0, 0.3, 100.0),
    "n50": (50.0, 300.0, 0.2, 100.0),
    "n60": (60.0, 3750.0, 0.2, 175.0),
}
#: law -> (the ``aqm compare`` entry that sets it up for the case, controller values on top)
LAWS: dict[str, tuple[str, dict[str, Any]]] = {
    "red": ("red", {}), "red_wait": ("red", {"red.spacing": "wait"}), "pie": ("pie", {}),
    "pid": ("optimum", {})}
#: the plant models, the reference first; ``native`` runs only the laws ns-3 has (:data:`NATIVE`)
MODELS = ("packet", "fluid", "flows", "native", "linux", "linux_cubic")
#: the laws with a native ns-3 queue disc (docs/validation.md's ``ns-3 native`` column)
NATIVE = ("red", "red_wait", "pie")
#: the plant values of a column that is not a plant model's name: the packet plant's network
#: with ns-3's own queue disc, the Linux plant with cubic
COLUMN_VALUES = {"native": {"model": "packet"}, "linux_cubic": {"model": "linux", "linux_tcp": "cubic"}}
#: the Linux columns run in real time: never a default, only when --models names them
REAL_TIME_COLUMNS = ("linux", "linux_cubic")
#: metric -> (header, unit, format)
METRICS = {"q_mean": ("mean queue", "packets", ".4g"), "q_std": ("queue std", "packets", ".3g"),
           "signal_rate": ("signal rate", "signals/packet", ".3g"), "W_mean": ("mean window", "packets", ".3g")}
#: PIE's ECN threshold (RFC 8033 section 5.1, mark_ecnth): above it PIE drops even ECN-capable packets
PIE_MARK_ECNTH = 0.1
#: the targets: model -> (reference model, metrics, laws, relative tolerance); issue 10's for the
#: fluid and per-flow models against the packet plant, issue 18's for the project's PIE on the
#: packet plant against ns-3's own PieQueueDisc on the same network
TARGETS = {"flows": ("packet", tuple(METRICS), tuple(LAWS), 0.15),
           "fluid": ("packet", ("q_mean", "W_mean"), ("red",), 0.10),
           "packet": ("native", ("q_mean", "q_std", "signal_rate"), ("pie",), 0.10)}


# ---------------------------------------------------------------------------- the cell
def validate_cell(spec: Mapping[str, Any]) -> dict[str, Any]:
    """One closed loop in-process, summarised after the transient; plus a decimated trajectory.

    ``spec``: ``values`` ({node: {parameter: value}}), ``q_ref`` [packets],
    ``transient_end`` [s], ``trace_points``, ``native`` (true: ns-3's own queue disc
    for the law instead of the controller, :func:`aqm_bringup.native.native_loop`).
    Returns ``{"metrics": {...}, "trace": {"t", "q", "W"}}``; the metrics (over t >=
    transient_end) are ``q_mean``, ``q_std``, ``q_p5``, ``q_p95`` [packets],
    ``signal_rate`` [signals/packet], ``signals_per_s`` [signals/s], ``W_mean``
    [packets], ``p_mean`` (the controller's p; NaN for native), ``in_band``
    (fraction of samples with q within +-10 % of q_ref), ``utilisation`` (mean),
    ``marks``, ``drops``, ``timeouts`` [events, where the plant counts them], and
    ``pW2`` = signal_rate * W_mean^2 (the fluid model's equilibrium puts p W^2 at 2).
    """
    from .loop_cells import _decimate, plant_loop, run_metrics
    from .native import native_loop
    from .stack_config import load_stack_config

    config = load_stack_config(None, spec["values"])
    trace = (native_loop if spec.get("native") else plant_loop)(config.plant, config.controller)
    q_ref = float(spec["q_ref"])
    t0 = float(spec["transient_end"])
    m = run_metrics(trace, q_ref, transient_end=t0)
    t = np.asarray(trace["t"], dtype=float)
    after = t >= t0
    q, W = np.asarray(trace["q"], dtype=float)[after], np.asarray(trace["W"], dtype=float)[after]
    span = float(t[after][-1] - t[after][0])
    out = {"q_mean": float(q.mean()), "q_std": float(q.std()), "W_mean": float(W.mean()),
           "q_p5": float(np.percentile(q, 5)), "q_p95": float(np.percentile(q, 95)),
           "signal_rate": m.get("signal_rate", math.nan),
           "signals_per_s": m.get("signals", math.nan) / span if span > 0 else math.nan,
           "p_mean": float(np.asarray(trace["p"], dtype=float)[after].mean()),
           "in_band": float(np.mean(np.abs(q - q_ref) <= 0.1 * q_ref)),
           "utilisation": float(np.asarray(trace["utilisation"], dtype=float)[after].mean()),
           "timeouts": m.get("timeouts", math.nan)}
    idx = np.flatnonzero(after)
    for key in ("marks", "drops", "fast_recoveries", "ecn_reductions"):
        if key in trace:
            c = np.asarray(trace[key], dtype=float)
            out[key] = float(c[idx[-1]] - c[idx[0]])
    out["pW2"] = out["signal_rate"] * out["W_mean"] ** 2
    if "ecn_reductions" in out and out.get("marks"):
        out["reductions_per_mark"] = out["ecn_reductions"] / out["marks"]
    return {"metrics": out, "trace": _decimate(trace, ["t", "q", "W"], int(spec.get("trace_points", 1000)))}


# ---------------------------------------------------------------------------- the sweep
@dataclass
class ValidationResult:
    """What ``aqm validate`` computed.

    ``metrics[(case, law, model)]``: metric -> list over seeds (None: failed);
    ``traces[(case, law, model)]``: the first seed's decimated trajectory;
    ``designs[(case, law)]``: the design cell's result (controller values, info).
    """

    cases: list[str]
    laws: list[str]
    models: list[str]
    seeds: list[int]
    duration: float
    transient: float
    metrics: dict[tuple, dict[str, list]]
    traces: dict[tuple, dict]
    designs: dict[tuple, dict]
    failures: list[dict]
    executor: str
    wall_seconds: float
    cells: dict[str, float] = field(default_factory=dict)
    unavailable: dict[str, str] = field(default_factory=dict)

    def mean(self, case: str, law: str, model: str, metric: str) -> float:
        """Mean over the seeds (NaN if none finished)."""
        vals = [v for v in self.metrics.get((case, law, model), {}).get(metric, []) if v is not None]
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.mean(vals)) if vals else math.nan

    def spread(self, case: str, law: str, model: str, metric: str) -> float:
        vals = [v for v in self.metrics.get((case, law, model), {}).get(metric, []) if v is not None]
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0

    def rel(self, case: str, law: str, model: str, metric: str, reference: str = "packet") -> float:
        """Relative error of a model's mean against the reference model's (by default the
        packet-level plant's; NaN without it)."""
        ref = self.mean(case, law, reference, metric)
        x = self.mean(case, law, model, metric)
        return (x - ref) / abs(ref) if math.isfinite(ref) and ref != 0 else math.nan


def case_values(case: str, duration: float, overrides: Sequence[str] = ()) -> dict[str, dict]:
    """The stack values of a case: config/paper_example.yaml with the network, q0 and the run
    length replaced (the plant runs the network the controller is designed for), then
    ``overrides`` (``"node.param=value"`` texts, as ``aqm simulate --set``)."""
    from .stack_config import find_config, load_stack_config

    N, C, Tp, q0 = CASES[case]
    texts = [f"{PLANT_NODE}.{k}={x!r}" for k, x in (("N", N), ("C", C), ("Tp", Tp), ("duration", float(duration)))]
    texts += [f"{TUNER_NODE}.{k}={x!r}" for k, x in (("N", N), ("C", C), ("Tp", Tp), ("q0", q0))]
    texts += [f"{CONTROLLER_NODE}.C={C!r}", f"{CONTROLLER_NODE}.q_ref={q0!r}"]
    cfg = load_stack_config(find_config("paper_example.yaml"), [*texts, *overrides])
    return cfg.values


def column_plant_values(column: str) -> dict[str, Any]:
    """The plant values of a model column: its model (and what the model needs to run)."""
    from aqm_plant.params import MODEL_VALUES

    values = {"model": column, **COLUMN_VALUES.get(column, {})}
    return {**MODEL_VALUES.get(values["model"], {}), **values}


def law_plant_values(law: str) -> dict[str, Any]:
    """Plant values a law brings: PIE drops (even ECN-capable packets) above its ECN threshold."""
    return {"packet_drop_above": PIE_MARK_ECNTH} if law == "pie" else {}


def validate(cases: Sequence[str], laws: Sequence[str], models: Sequence[str], seeds: Sequence[int], *,
             duration: float = 100.0, transient: float = 20.0, out: str | os.PathLike = "results/validate",
             executor=None, fresh: bool = False, progress=None, overrides: Sequence[str] = ()) -> ValidationResult:
    """Run the validation sweep; every cell through :func:`aqm_bringup.runner.run_cells`.

    ``overrides``: ``"node.param=value"`` texts applied to every case (``--set``).
    """
    from .compare import DESIGN_CELL
    from .runner import CellCache, LocalExecutor, run_cells

    start = time.perf_counter()
    cache = CellCache(Path(out) / "cells")
    own = executor is None
    executor = LocalExecutor() if own else executor
    values = {c: case_values(c, duration, overrides) for c in cases}
    failures: list[dict] = []
    try:
        dkeys = [(c, law) for c in cases for law in laws]
        dspecs = [{"entry": LAWS[law][0], "tuner": values[c][TUNER_NODE], "controller": values[c][CONTROLLER_NODE],
                   "plant": values[c][PLANT_NODE], "options": {}} for c, law in dkeys]
        douts = run_cells(DESIGN_CELL, dspecs, executor=executor, cache=cache, fresh=fresh,
                          labels=[f"design {c} / {law}" for c, law in dkeys], progress=progress)
        designs = {}
        for key, o in zip(dkeys, douts):
            if o.ok:
                designs[key] = o.result
            else:
                failures.append({"cell": o.label, "error": o.error, "traceback": o.traceback})
        lkeys, lspecs = [], []
        # plant parameters set with --set win over those a law brings
        own_plant = {t.split("=", 1)[0].split(".", 1)[1] for t in overrides if t.startswith(PLANT_NODE + ".")}
        for (c, law) in dkeys:
            if (c, law) not in designs:
                continue
            v = values[c]
            ctl = {**v[CONTROLLER_NODE], **designs[(c, law)]["values"], **LAWS[law][1]}
            for model in models:
                if model == "native" and law not in NATIVE:
                    continue
                for seed in seeds:
                    law_values = {k: x for k, x in law_plant_values(law).items() if k not in own_plant}
                    pl = {**v[PLANT_NODE], **law_values, **column_plant_values(model), "seed": int(seed)}
                    lspecs.append({"values": {PLANT_NODE: pl, CONTROLLER_NODE: ctl, TUNER_NODE: v[TUNER_NODE]},
                                   "q_ref": float(v[TUNER_NODE]["q0"]), "native": model == "native",
                                   "transient_end": float(min(transient, 0.5 * duration)), "trace_points": 1000})
                    lkeys.append((c, law, model, int(seed)))
        # the slow ns-3 cells first, so that both cores stay busy to the end
        order = sorted(range(len(lkeys)), key=lambda i: (lkeys[i][2] not in ("packet", "native"),
                                                          -CASES[lkeys[i][0]][1]))
        louts = run_cells(VALIDATE_CELL, [lspecs[i] for i in order], executor=executor, cache=cache,
                          fresh=fresh, labels=["{} / {} / {} / seed {}".format(*lkeys[i]) for i in order],
                          progress=progress)
    finally:
        if own:
            executor.close()
    metrics: dict[tuple, dict[str, list]] = {}
    traces: dict[tuple, dict] = {}
    for i, o in zip(order, louts):
        c, law, model, seed = lkeys[i]
        row = metrics.setdefault((c, law, model), {})
        if not o.ok:
            failures.append({"cell": o.label, "error": o.error, "traceback": o.traceback})
            continue
        for k, x in o.result["metrics"].items():
            row.setdefault(k, []).append(x)
        if seed == int(seeds[0]):
            traces[(c, law, model)] = o.result["trace"]
    outs = [*douts, *louts]
    cells = {"design": len(douts), "loop": len(louts), "cached": sum(o.status == "cached" for o in outs),
             "failed": sum(not o.ok for o in outs),
             "compute_seconds": round(sum(o.compute_seconds for o in outs), 1)}
    return ValidationResult(list(cases), list(laws), list(models), [int(s) for s in seeds], float(duration),
                            float(transient), metrics, traces, designs, failures,
                            getattr(executor, "description", ""), time.perf_counter() - start, cells)


# ---------------------------------------------------------------------------- the table
def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:+.0f} %"


def comparisons(models: Sequence[str]) -> list[tuple[str, str]]:
    """The (model, reference) pairs of the table's error columns: each model against the
    packet plant, and the packet plant (the project's law) against ns-3's native one."""
    out = [(m, "packet") for m in models if m not in ("packet", "native")] if "packet" in models else []
    if "packet" in models and "native" in models:
        out.append(("packet", "native"))
    return out


def table_rows(res: ValidationResult) -> tuple[list[str], list[list[str]]]:
    """The validation table: header and rows (case, law, metric, each model's mean, the errors
    of :func:`comparisons`)."""
    pairs = comparisons(res.models)
    header = ["case", "law", "metric"] + [_NAMES[m] for m in res.models]
    header += [f"{_NAMES[m]} vs {_NAMES[r]}" for m, r in pairs]
    rows = []
    for c in res.cases:
        N, C, Tp, q0 = CASES[c]
        for law in res.laws:
            for metric, (name, unit, spec) in METRICS.items():
                row = [f"{c} ({N:g}, {C:g}, {Tp:g}, {q0:g})", law, f"{name} [{unit}]"]
                for m in res.models:
                    x, s = res.mean(c, law, m, metric), res.spread(c, law, m, metric)
                    noise = s <= 1e-9 * abs(x)            # equal runs up to rounding: no spread
                    row.append(fmt(x, spec) + ("" if noise or not s > 0 else f" ± {fmt(s, '.2g')}"))
                row += [_pct(res.rel(c, law, m, metric, r)) for m, r in pairs]
                rows.append(row)
    return header, rows


_NAMES = {"packet": "packet", "fluid": "fluid", "flows": "per-flow", "native": "ns-3 native",
          "linux": "linux reno", "linux_cubic": "linux cubic"}


def _text_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    line = lambda r: "  ".join(str(x).ljust(w) for x, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(out + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def target_check(res: ValidationResult) -> list[tuple[str, str, str, str, float, bool]]:
    """Every (model, case, law, metric) a target names: (model, case, law, metric, error, met)."""
    out = []
    for model, (ref, metrics, laws, tol) in TARGETS.items():
        if model not in res.models or ref not in res.models:
            continue
        for c in res.cases:
            for law in res.laws:
                if law not in laws:
                    continue
                for metric in metrics:
                    e = res.rel(c, law, model, metric, ref)
                    out.append((model, c, law, metric, e, bool(math.isfinite(e) and abs(e) <= tol)))
    return out


# ---------------------------------------------------------------------------- figures
def plot_figures(res: ValidationResult, directory: str | os.PathLike) -> list[Path]:
    """validation_queues.png (the three models' queues per case and law, first seed) and
    validation_bars.png (signal rate and mean window, mean and spread over the seeds)."""
    from .loop_figures import _pyplot

    plt = _pyplot()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    colours = {"packet": "k", "fluid": "C0", "flows": "C3", "native": "C2", "linux": "C1",
               "linux_cubic": "C4"}
    fig, axes = plt.subplots(len(res.cases), len(res.laws), figsize=(5.2 * len(res.laws), 3.0 * len(res.cases)),
                             squeeze=False, sharex=True)
    for i, c in enumerate(res.cases):
        q0 = CASES[c][3]
        for j, law in enumerate(res.laws):
            ax = axes[i, j]
            for m in res.models:
                tr = res.traces.get((c, law, m))
                if tr:
                    ax.plot(tr["t"], tr["q"], lw=0.8 if m == "packet" else 0.9, color=colours[m],
                            alpha=0.9, label=_NAMES[m])
            ax.axhline(q0, color="k", ls=":", lw=0.7)
            ax.axvline(res.transient, color="0.6", ls="--", lw=0.6)
            N, C, Tp, _ = CASES[c]
            ax.set_title(f"{law.upper()}, N = {N:g}, C = {C:g}, Tp = {Tp:g}", fontsize=9)
            ax.set_ylim(0, 3 * q0)
            ax.grid(True, alpha=0.3)
            if j == 0:
                ax.set_ylabel("q [packets]")
            if i == len(res.cases) - 1:
                ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"queue of the three plant models (seed {res.seeds[0]}); dotted: q0, dashed: end of transient",
                 fontsize=10)
    fig.tight_layout()
    written = [directory / "validation_queues.png"]
    fig.savefig(written[0], dpi=90)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    groups = [(c, law) for c in res.cases for law in res.laws]
    x = np.arange(len(groups))
    w = 0.8 / max(1, len(res.models))
    for ax, metric in zip(axes, ("signal_rate", "W_mean")):
        for k, m in enumerate(res.models):
            ys = [res.mean(c, law, m, metric) for c, law in groups]
            es = [res.spread(c, law, m, metric) for c, law in groups]
            ax.bar(x + (k - (len(res.models) - 1) / 2) * w, ys, w, yerr=es, color=colours[m], label=_NAMES[m],
                   capsize=2)
        ax.set_xticks(x, [f"{c}\n{law}" for c, law in groups], fontsize=7)
        name, unit, _ = METRICS[metric]
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"after t = {res.transient:g} s, mean ± std over {len(res.seeds)} seeds", fontsize=10)
    fig.tight_layout()
    written.append(directory / "validation_bars.png")
    fig.savefig(written[1], dpi=90)
    plt.close(fig)
    return written


# ---------------------------------------------------------------------------- the document
def document(res: ValidationResult, *, figures: Sequence[str], command: str, versions: Mapping[str, str],
             discussion: Sequence[str] = ()) -> str:
    """docs/validation.md: the command, versions, the table, the targets, figures, discussion."""
    header, rows = table_rows(res)
    lines = ["# Validation: the fluid and per-flow models against packet-level TCP (ns-3)", "",
             "Generated by `aqm validate`; every number below is from this run.", "",
             "```", command, "```", "",
             "Versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()) + f"; executor: {res.executor}; "
             f"{res.cells.get('loop', 0)} loop cells ({res.cells.get('cached', 0)} cached), "
             f"{res.cells.get('compute_seconds', 0):.0f} s of worker time.", "",
             f"Each run lasts {res.duration:g} s of simulated time; the metrics are taken over "
             f"t >= {res.transient:g} s and averaged over the seeds {', '.join(map(str, res.seeds))} "
             "(± the spread over the seeds). The signal rate is marks plus drops per packet arriving "
             "at the queue (for the fluid model, the flow of marks sum p A dt plus the overflow). "
             "The laws are set for each case as `aqm compare` sets them: `red` is RED with "
             "min_th = q0/2, max_th = 3 q0/2, max_p = 2 p0, w_q = 0.002, gentle, its marks spaced "
             "by Floyd's count (the controller's default `red.spacing: count`), `red_wait` the same "
             "RED with ns-3's default wait spacing (`red.spacing: wait`); `pie` is PIE with RFC "
             "8033's defaults and target q0/C, its queue delay the sojourn time the plant measures "
             "(`pie.qdelay_estimator: sojourn`, the default: what ns-3's PieQueueDisc and Linux's "
             f"sch_pie use), which drops (even ECN-capable packets) when its probability is above "
             f"{PIE_MARK_ECNTH:g} (RFC 8033's mark_ecnth); `pid` is the tuner's certified optimum "
             "(derived coefficients) designed for the case. The plant runs the network the "
             "controller is designed for. `ns-3 native` is the packet plant's network with ns-3's "
             "own queue disc for the law (RedQueueDisc, PieQueueDisc) configured from the same "
             "parameters instead of the controller (`aqm_bringup/native.py`); `packet vs ns-3 "
             "native` is the project's law on the packet plant against it.", "",
             md_table(header, rows), ""]
    checks = target_check(res)
    if checks:
        lines += ["## The targets", ""]
        for model, (ref, metrics, laws, tol) in TARGETS.items():
            mine = [ch for ch in checks if ch[0] == model]
            if not mine:
                continue
            met = [ch for ch in mine if ch[5]]
            lines.append(f"- **{_NAMES[model]}** within {100 * tol:g} % of {_NAMES[ref]} on "
                         f"{', '.join(METRICS[m][0] for m in metrics)} under {', '.join(laws)}: "
                         f"{len(met)} of {len(mine)} met.")
            for _, c, law, metric, e, ok in mine:
                if not ok:
                    lines.append(f"  - missed: {c} / {law} / {METRICS[metric][0]}: {_pct(e)}")
        lines.append("")
    extra = ["## Further measurements", "",
             "Over t >= the transient as above (timeouts: over the whole run, the start included); "
             "p is the controller's output, p W² the signal rate times the squared mean window (the "
             "fluid model's equilibrium puts it at 2; meaningful where the queue is steady).", "",
             md_table(["case", "law", "model", "p (mean)", "p W² (signal rate × W²)", "signals/s",
                       "q p5 .. p95 [packets]", "utilisation", "timeouts (whole run)", "q within ±10 % of q0",
                       "window reductions per mark"],
                      [[c, law, _NAMES[m], fmt(res.mean(c, law, m, "p_mean"), ".3g"),
                        fmt(res.mean(c, law, m, "pW2"), ".3g"), fmt(res.mean(c, law, m, "signals_per_s"), ".3g"),
                        f"{fmt(res.mean(c, law, m, 'q_p5'), '.3g')} .. {fmt(res.mean(c, law, m, 'q_p95'), '.3g')}",
                        fmt(res.mean(c, law, m, "utilisation"), ".3f"),
                        fmt(res.mean(c, law, m, "timeouts"), ".3g"), fmt(res.mean(c, law, m, "in_band"), ".2f"),
                        fmt(res.mean(c, law, m, "reductions_per_mark"), ".2f")]
                       for c in res.cases for law in res.laws for m in res.models
                       if (c, law, m) in res.metrics]), ""]
    lines += extra
    if figures:
        lines += ["## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures] + [""]
    if res.failures:
        lines += ["## Failed cells", ""] + [f"- {f['cell']}: {f['error']}" for f in res.failures] + [""]
    lines += list(discussion)
    return "\n".join(lines).rstrip() + "\n"


# ---------------------------------------------------------------------------- the command
def _names(text: str | None, known: Sequence[str], what: str) -> list[str]:
    from .compare import _names as names

    return names(text, dict.fromkeys(known), what, list(known))


def add_arguments(p: argparse.ArgumentParser, verb: str) -> None:
    p.add_argument("--cases", metavar="LIST", help="comma-separated cases (default all: " + ", ".join(
        f"{c} = (N, C, Tp, q0) = {tuple(float(x) for x in v)}" for c, v in CASES.items()) + ")")
    p.add_argument("--laws", metavar="LIST", help=f"comma-separated laws (default {','.join(LAWS)})")
    p.add_argument("--models", metavar="LIST",
                   help="comma-separated plant models (default: packet and native where ns-3 is installed, "
                        "fluid, flows; native: ns-3's own queue disc for RED and PIE on the packet plant's network)")
    p.add_argument("--seeds", default="3", metavar="N|LIST", help="seeds 1..N, or a list (default 3)")
    p.add_argument("--duration", type=float, default=100.0, metavar="S", help="simulated seconds (default 100)")
    p.add_argument("--transient", type=float, default=20.0, metavar="S",
                   help="metrics over t >= this (default 20 s; at most half the run)")
    p.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                   help="override one parameter of every case, e.g. --set aqm_plant.flows_timeouts=false "
                        "(repeatable; an ablation of the per-flow model's mechanisms)")
    p.add_argument("--out", default="results/validate", metavar="DIR",
                   help="output directory: the cell cache (default results/validate)")
    p.add_argument("--fresh", action="store_true", help="recompute every cell (ignore the cache)")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the cells on a Dask cluster (tcp://host:8786)")
    p.add_argument("--doc", metavar="FILE", help="write the document (e.g. docs/validation.md)")
    p.add_argument("--figures", metavar="DIR", help="where the PNGs go (default: --out)")
    p.add_argument("--no-plot", action="store_true", help="no figures")


def _resolve(args):
    from .compare import _seeds, plant_models

    avail = plant_models()
    avail.update({c: avail.get(v["model"]) for c, v in COLUMN_VALUES.items()})
    models = (_names(args.models, MODELS, "models") if args.models else
              [m for m in MODELS if avail.get(m) is None and m not in REAL_TIME_COLUMNS])
    for m in models:
        if avail.get(m) is not None:
            raise ParameterError(f"--models: {m!r} cannot run here: {avail[m]}")
    cases = _names(args.cases, list(CASES), "cases")
    laws = _names(args.laws, list(LAWS), "laws")
    seeds = _seeds(args.seeds)
    for name in ("duration", "transient"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ParameterError(f"--{name} = {v!r} is out of range: must be > 0")
    if args.workers is not None and args.workers < 1:
        raise ParameterError(f"--workers = {args.workers!r} is out of range: must be >= 1")
    missing = {m: why for m, why in avail.items() if why is not None and m in MODELS}
    case_values(cases[0], args.duration, args.set)      # a bad --set is refused here, before any cell
    return cases, laws, models, seeds, missing


def _command(args, cases, laws, models, seeds) -> str:
    parts = ["aqm validate", f"--cases {','.join(cases)}", f"--laws {','.join(laws)}",
             f"--models {','.join(models)}", f"--seeds {','.join(map(str, seeds))}",
             f"--duration {args.duration:g}", f"--transient {args.transient:g}"]
    parts += [f"--set {text}" for text in args.set]
    for flag, value in (("--doc", args.doc), ("--figures", args.figures)):
        if value is not None:
            parts.append(f"{flag} {value}")
    return " ".join(parts)


def run(args) -> int:
    from .compare_report import versions
    from .runner import open_sweep, print_progress, say

    opened = open_sweep(args, _resolve)
    if opened is None:
        return 2
    (cases, laws, models, seeds, missing), executor = opened
    say(f"== aqm validate: {len(cases)} cases x {len(laws)} laws x {len(models)} models ({', '.join(models)}) "
        f"x {len(seeds)} seeds, {args.duration:g} s each, on {executor.description}; cells cached in "
        f"{Path(args.out) / 'cells'}")
    for m, why in missing.items():
        say(f"   not available: model {m}: {why}")
    with executor:
        res = validate(cases, laws, models, seeds, duration=args.duration, transient=args.transient,
                       out=args.out, executor=executor, fresh=args.fresh, progress=print_progress,
                       overrides=args.set)
    res.unavailable = missing
    header, rows = table_rows(res)
    print(_text_table(header, rows))
    for model, c, law, metric, e, ok in target_check(res):
        if not ok:
            print(f"   target missed: {_NAMES[model]} {c}/{law}/{METRICS[metric][0]}: {_pct(e)}")
    figures = [] if args.no_plot else plot_figures(res, args.figures or args.out)
    if args.doc:
        doc = Path(args.doc)
        doc.parent.mkdir(parents=True, exist_ok=True)
        rel = [os.path.relpath(f, doc.parent).replace(os.sep, "/") for f in figures]
        discussion = _discussion_file(doc)
        doc.write_text(document(res, figures=rel, command=_command(args, cases, laws, models, seeds),
                                versions=versions(), discussion=discussion))
        print(f"   document {doc}")
    for f in figures:
        print(f"   figure   {f}")
    say(f"== {res.cells['design'] + res.cells['loop']} cells ({res.cells['cached']} cached, "
        f"{res.cells['failed']} failed), {res.wall_seconds:.1f} s wall")
    for f in res.failures:
        say(f"   FAILED {f['cell']}: {f['error']}")
    return 1 if res.failures else 0


#: the marker after which docs/validation.md keeps the hand-written discussion across regenerations
DISCUSSION_MARK = "<!-- discussion: kept by aqm validate -->"


def _discussion_file(doc: Path) -> list[str]:
    """The discussion of an existing document (from :data:`DISCUSSION_MARK` on), kept as it is."""
    try:
        text = doc.read_text()
    except OSError:
        return [DISCUSSION_MARK, ""]
    i = text.find(DISCUSSION_MARK)
    return text[i:].rstrip("\n").splitlines() + [""] if i >= 0 else [DISCUSSION_MARK, ""]
