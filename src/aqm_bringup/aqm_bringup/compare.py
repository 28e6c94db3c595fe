"""``aqm compare``: the paper's comparison, with the baselines as their authors specify them.

Cases (:data:`CASES`: the paper's example and its robustness scenario, each a
stack config in ``config/``) x controllers (:data:`ENTRIES`: the paper's
published PID points, the tuner's designs, Hollot's PI, PIE, RED) x plant
models (:func:`plant_models`: those this install can run) x seeds.  Two kinds
of cells go through the sweep runner (:mod:`aqm_bringup.runner`, cached in the
output directory, local processes or a Dask cluster):

1. a *design* cell per (case, controller): :func:`design_cell` turns the case's
   values into the controller's parameter values (and a linear analysis);
2. a *loop* cell per (case, controller, plant, seed): :func:`aqm_bringup.loop_cells.loop_cell`.

The rows (mean and spread over the seeds) are made from the cells' results;
:mod:`aqm_bringup.compare_report` turns them into the tables, the paper's claims
checked, the figures and ``docs/results.md``.

New designs and plants plug in here: an :class:`Entry` names a function
``values(ctx) -> (controller values, info)``; its ``requires`` says whether this
install has what it needs; :func:`plant_models` lists the
plant models of ``aqm_plant.params.MODELS`` that can run here (``packet`` when
its ns-3 bindings are installed).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from aqm_bringup.closed_loop import PAPER_NOMINAL, PAPER_OPTIMUM, PAPER_REMARK_POINT
from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
from aqm_common.jsonutil import dumps
from aqm_common.params import ParameterError, did_you_mean, validate
from aqm_common.text import fmt

__all__ = ["Case", "Entry", "CASES", "ENTRIES", "COLUMNS", "plant_models", "available_entries",
           "design_cell", "CompareResult", "Row", "Stat", "compare", "add_arguments", "run"]

DESIGN_CELL = "aqm_bringup.compare:design_cell"
LOOP_CELL = "aqm_bringup.loop_cells:loop_cell"



# ---------------------------------------------------------------------------- cases
@dataclass(frozen=True)
class Case:
    """One network scenario: a stack config and the simulated time of its runs [s]."""

    name: str
    config: str
    title: str
    duration: float


CASES = {
    "example": Case("example", "paper_example.yaml",
                    "the paper's example: designed for N = 50, C = 300 packets/s, Tp = 0.2 s; real "
                    "plant N = 40, C = 250 packets/s, Tp = 0.3 s; q0 = 100 packets; from an empty "
                    "queue", 100.0),
    "robustness": Case("robustness", "paper_robustness.yaml",
                       "the paper's robustness scenario: N, C, Tp random signals plus pulses around "
                       "45 flows, 250 packets/s, 0.8 s; the controller knows N = 50, C = 300 "
                       "packets/s, Tp = 0.7 s; q0 = 100 packets", 200.0),
}


def network_box(plant: Mapping[str, Any], tuner: Mapping[str, Any]) -> list[list[float]]:
    """The (N, C, Tp) ranges the robust design covers for a case.

    Constant network: from the nominal (tuner) to the real (plant) values.
    ``paper_robustness``: mean - 2 std to mean + amplitude + 2 std of each
    quantity (std = sqrt(variance)), the range the scenario stays in ~95 % of
    the time; N, C at least 1, Tp at least 0.
    """
    if plant["scenario"] != "paper_robustness":
        return [sorted([float(tuner[k]), float(plant[k])]) for k in ("N", "C", "Tp")]
    box = []
    for k, floor in (("N", 1.0), ("C", 1.0), ("Tp", 0.0)):
        mean, std = plant[f"robust_{k}_mean"], math.sqrt(plant[f"robust_{k}_variance"])
        amp = plant[f"robust_{k}_amplitude"]
        box.append([max(floor, mean + min(0.0, amp) - 2 * std), mean + max(0.0, amp) + 2 * std])
    return box


def real_network(plant: Mapping[str, Any]) -> tuple[float, float, float]:
    """The real plant's (N, C, Tp): as configured, or the scenario's means."""
    if plant["scenario"] == "paper_robustness":
        return tuple(float(plant[f"robust_{k}_mean"]) for k in ("N", "C", "Tp"))
    return float(plant["N"]), float(plant["C"]), float(plant["Tp"])


# ---------------------------------------------------------------------------- controllers
@dataclass
class DesignContext:
    """What a controller's design may use: the case's validated values (JSON-ready)."""

    tuner: dict
    controller: dict
    plant: dict
    options: dict

    @property
    def nominal(self) -> tuple[float, float, float, float]:
        t = self.tuner
        return float(t["N"]), float(t["C"]), float(t["Tp"]), float(t["q0"])

    def loop_kwargs(self, **changes) -> dict:
        """The tuner's design keyword arguments without the network and the decay rate (the
        loop, weights, coefficients: what every design and evaluation of this case shares)."""
        from aqm_tuner.params import design_kwargs

        kw = design_kwargs({**self.tuner, **changes})
        return {k: v for k, v in kw.items() if k not in ("N", "C", "Tp", "q0", "decay")}


@dataclass(frozen=True)
class Entry:
    """A controller of the comparison.

    ``values(ctx) -> (controller values, info)`` gives the controller
    parameters (on top of the case's controller section) and a JSON-ready
    description; ``requires() -> None | reason`` says whether this install
    can build it.
    """

    name: str
    label: str
    values: Callable[[DesignContext], tuple[dict, dict]]
    requires: Callable[[], str | None] = lambda: None
    #: the cases it belongs to (None: every case)
    cases: tuple[str, ...] | None = None

    def applies(self, case: str) -> bool:
        return self.cases is None or case in self.cases


def _pid(ctx: DesignContext, kp: float, ki: float, kd: float) -> dict:
    """PID values as the tuner sets the controller up: q_ref = q0, p_ff = p0, its filter."""
    from aqm_tuner.linear_model import operating_point

    op = operating_point(*ctx.nominal)
    return {"law": "pid", "kp": float(kp), "ki": float(ki), "kd": float(kd), "q_ref": op.q0,
            "p_ff": op.p0, "derivative_filter_tc": float(ctx.tuner["derivative_filter_tc"])}


def linear_analysis(ctx: DesignContext, kp: float, ki: float, kd: float) -> dict:
    """Psi and spectral abscissa [1/s] of gains (Kp, Ki, Kd) on the tuner's loop model.

    On the nominal network (the one the controller knows) and on the real one
    (the plant's, or the scenario's means); derived coefficients, the tuner's
    digital loop.
    """
    from aqm_tuner.design import evaluate
    from aqm_tuner.linear_model import operating_point

    kw = ctx.loop_kwargs(coefficients="derived")
    out = {}
    q0 = ctx.nominal[3]
    for where, net in (("nominal", ctx.nominal[:3]), ("real", real_network(ctx.plant))):
        op = operating_point(*net, q0)
        ev = evaluate(op.K * ki, op.K * kp, op.K * kd + op.R0, *net, q0, **kw)
        out[f"psi_{where}"] = ev.psi
        out[f"abscissa_{where}"] = ev.spectral_abscissa
        out[f"stable_{where}"] = bool(ev.stable)
    return out


def _fixed(gains: tuple[float, float, float], text: str):
    def values(ctx: DesignContext):
        kp, ki, kd = gains
        return _pid(ctx, kp, ki, kd), {"gains": {"Kp": kp, "Ki": ki, "Kd": kd}, "rule": text,
                                       **linear_analysis(ctx, kp, ki, kd)}
    return values


def boundary_gains(r1: float = 3.15, r2: float = 2.2460, network=PAPER_NOMINAL, **loop) -> tuple:
    """The paper's r1 = 3.15 slice at its optimum's r2, with r0 raised to the stability boundary.

    (Kp, Ki, Kd) of the point (r0*, r1, r2) where r0* is the largest r0 with a
    stable loop (bisection of the tuner's stability test to 1e-7 relative),
    on the loop that runs (``loop``: the tuner's digital-loop keywords).
    """
    import numpy as _np

    from aqm_tuner.design import design_model
    from aqm_tuner.linear_model import gains_from_r
    from aqm_tuner.stability import decide_unstable

    model = design_model(*network, **{k: loop[k] for k in ("coefficients", "sample_period", "latency",
                                                            "derivative_filter_tc") if k in loop})

    def stable(r0: float) -> bool:
        return decide_unstable(model, _np.array([[r0, r1, r2]]))[0] == 0

    lo, hi = 1.2189, 2.0
    if not stable(lo):
        raise ValueError(f"the paper's optimum (r0 = {lo}, r1 = {r1}, r2 = {r2}) is not stable on this loop")
    while stable(hi):
        lo, hi = hi, 2.0 * hi
        if hi > 1e4:
            raise ValueError("no stability boundary in r0 above the paper's optimum")
    while hi - lo > 1e-7 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return gains_from_r(hi, r1, r2, model.op) + (hi,)


def _paper_boundary(known: bool):
    def values(ctx: DesignContext):
        net = ctx.nominal if known else PAPER_NOMINAL
        kp, ki, kd, r0 = boundary_gains(network=net, **ctx.loop_kwargs(coefficients="derived"))
        where = "the network the controller knows" if known else "the paper's nominal network"
        return _pid(ctx, kp, ki, kd), {
            "gains": {"Kp": kp, "Ki": ki, "Kd": kd},
            "rule": f"r1 = 3.15, r2 = 2.246, r0 raised to the stability boundary, r0 = {r0:.6g} "
                    f"({where}, the loop that runs)",
            **linear_analysis(ctx, kp, ki, kd)}
    return values


def _paper_point_known(ctx: DesignContext):
    """The paper's optimum as a point (r0, r1, r2) = (1.2189, 3.15, 2.246), at the known network."""
    from aqm_tuner.linear_model import gains_from_r, operating_point

    kp, ki, kd = gains_from_r(1.2189, 3.15, 2.2460, operating_point(*ctx.nominal))
    return _pid(ctx, kp, ki, kd), {"gains": {"Kp": kp, "Ki": ki, "Kd": kd},
                                   "rule": "the paper's optimum (r0, r1, r2) = (1.2189, 3.15, 2.246) "
                                           "mapped to gains at the network the controller knows",
                                   **linear_analysis(ctx, kp, ki, kd)}


def _design_result(ctx: DesignContext, decay_networks=None, **changes):
    from aqm_tuner.design import design
    from aqm_tuner.params import design_kwargs

    tuner = {**ctx.tuner, **changes}
    return design(**design_kwargs(tuner), decay_networks=decay_networks).to_dict(), tuner


def _from_design(result: dict, tuner: dict, ctx: DesignContext, rule: str):
    from aqm_tuner.params import controller_values

    g = result["gains"]
    values = {"law": "pid", **controller_values(result, tuner)}
    return values, {"gains": dict(g), "rule": rule, "design_psi": result["psi"],
                    "design_abscissa": result["spectral_abscissa"],
                    **linear_analysis(ctx, g["Kp"], g["Ki"], g["Kd"])}


def _optimum(coefficients: str):
    def values(ctx: DesignContext):
        result, tuner = _design_result(ctx, coefficients=coefficients)
        return _from_design(result, tuner, ctx, f"certified minimum of Psi ({coefficients} coefficients)")
    return values


#: the decay rate [1/s] of the ``decay`` controller (``--decay`` overrides it): for the
#: paper's example the largest 0.05 step at which one PID still places every root left of
#: -sigma on the design network and on the real plant (0.65; 0.7 is out of reach; docs/tuning.md
#: section 15), less a step so that it is not at the edge of what is reachable
DECAY_SIGMA = 0.6


def _decay(ctx: DesignContext):
    sigma = float(ctx.options.get("decay", DECAY_SIGMA))
    real = real_network(ctx.plant)
    result, tuner = _design_result(ctx, decay=sigma, decay_networks=[real])
    rule = (f"min Psi with every root left of Re s = -{sigma:.4g} 1/s on the network it is designed "
            f"for and, with the same gains, on the real plant (N, C, Tp) = "
            f"({real[0]:g}, {real[1]:g}, {real[2]:g})")
    values, info = _from_design(result, tuner, ctx, rule)
    return values, {**info, "sigma": sigma}


def _robust(ctx: DesignContext):
    from aqm_tuner.robust import networks_from_box, robust_design

    box = network_box(ctx.plant, ctx.tuner)
    q0 = ctx.nominal[3]
    res = robust_design(networks_from_box(*[tuple(b) for b in box], q0), **ctx.loop_kwargs())
    g = res.gains.to_dict()
    text = ", ".join(f"{k} in [{lo:.4g}, {hi:.4g}]" for k, (lo, hi) in zip(("N", "C", "Tp"), box))
    return _pid(ctx, g["Kp"], g["Ki"], g["Kd"]), {
        "gains": g, "rule": f"min worst-case Psi over the vertices of {text}",
        "design_psi": res.worst_psi, **linear_analysis(ctx, g["Kp"], g["Ki"], g["Kd"])}


def _hollot(pm: bool):
    def values(ctx: DesignContext):
        from aqm_tuner.baseline_designs import hollot_pi, hollot_pi_pm

        d = hollot_pi_pm(*ctx.nominal) if pm else hollot_pi(*ctx.nominal)
        a, b = d.coefficients(float(ctx.controller["sample_period"]))
        return d.controller_values(), {
            "gains": {"Kp": d.kp, "Ki": d.ki, "Kd": 0.0}, "z": d.z, "omega_g": d.omega_g,
            "phase_margin": d.phase_margin, "R0": d.R0,
            "rule": f"zero at the TCP pole z = {d.z:.4g} rad/s, {d.rule} (omega_g = {d.omega_g:.4g} rad/s, "
                    f"phase margin {d.phase_margin:.3g} deg); a = {a:.5g}, b = {b:.5g} at "
                    f"{float(ctx.controller['sample_period']):g} s",
            **linear_analysis(ctx, d.kp, d.ki, 0.0)}
    return values


def _pie(tuned: bool):
    def values(ctx: DesignContext):
        from aqm_tuner.baseline_designs import hollot_pi_pm, pie_default, pie_tuned

        if tuned:
            pi = hollot_pi_pm(*ctx.nominal)
            d = pie_tuned(*ctx.nominal, kp=pi.kp, ki=pi.ki,
                          rule=f"equivalent PI at p0 = Hollot's PI at phase margin {pi.phase_margin:.3g} deg")
        else:
            d = pie_default(*ctx.nominal)
        return d.controller_values(), {
            "gains": {"Kp": d.kp, "Ki": d.ki, "Kd": 0.0}, "equivalent_pi": True,
            "rule": f"{d.rule}: alpha = {d.alpha:.4g}, beta = {d.beta:.4g} 1/s, target {d.target:.4g} s, "
                    f"T_UPDATE {d.t_update:g} s (scale {d.scale:g} at p0 = {d.p0:.4g})",
            **linear_analysis(ctx, d.kp, d.ki, 0.0)}
    return values


def _red(ctx: DesignContext):
    from aqm_tuner.baseline_designs import red_for_network

    d = red_for_network(*ctx.nominal)
    return d.controller_values(), {
        "rule": f"min_th = {d.min_th:g}, max_th = {d.max_th:g} packets, max_p = {d.max_p:.4g} (2 p0), "
                f"w_q = {d.w_q:g}, gentle"}


ENTRIES: dict[str, Entry] = {e.name: e for e in [
    Entry("paper_optimum", "paper's optimum (r1 = 3.15)", _fixed(PAPER_OPTIMUM, "the paper's published optimum")),
    Entry("paper_remark", "paper's remark point (r1 = 1)",
          _fixed(PAPER_REMARK_POINT, "the paper's remark point")),
    Entry("paper_boundary", "paper's slice r1 = 3.15, boundary point", _paper_boundary(False)),
    Entry("paper_optimum_known", "paper's optimum point at the known network", _paper_point_known,
          cases=("robustness",)),
    Entry("paper_boundary_known", "paper's boundary point at the known network", _paper_boundary(True),
          cases=("robustness",)),
    Entry("optimum", "certified optimum (derived)", _optimum("derived")),
    Entry("optimum_paper", "certified optimum (paper coefficients)", _optimum("paper")),
    Entry("decay", "decay-constrained optimum (design and real network)", _decay, cases=("example",)),
    Entry("robust", "robust design (box)", _robust),
    Entry("pi_hollot", "Hollot's PI (crossover at the TCP pole)", _hollot(False)),
    Entry("pi_hollot_pm", "Hollot's PI (published phase margin)", _hollot(True)),
    Entry("pie", "PIE (RFC 8033 defaults)", _pie(False)),
    Entry("pie_tuned", "PIE (tuned)", _pie(True)),
    Entry("red", "RED (set for the case)", _red),
]}

#: the controller names before 0.3 ("seed" meant the paper): still accepted by --laws, with a warning
RENAMED_ENTRIES = {old: old.replace("seed_", "paper_", 1) for old in (
    "seed_optimum", "seed_remark", "seed_boundary", "seed_optimum_known", "seed_boundary_known")}


def available_entries() -> dict[str, str | None]:
    """entry name -> None if this install can build it, else the reason."""
    return {name: e.requires() for name, e in ENTRIES.items()}


def design_cell(spec: Mapping[str, Any]) -> dict:
    """The design cell: ``{"entry", "tuner", "controller", "plant", "options"}`` -> values and info."""
    entry = ENTRIES[spec["entry"]]
    ctx = DesignContext(dict(spec["tuner"]), dict(spec["controller"]), dict(spec["plant"]),
                        dict(spec.get("options", {})))
    values, info = entry.values(ctx)
    return {"values": values, "info": info}


# ---------------------------------------------------------------------------- plants
def _packet_missing() -> str | None:
    """Why the packet-level plant cannot run here (None: it can)."""
    try:
        mod = importlib.import_module("aqm_plant.packet")
    except ImportError:
        mod = None
    for name in ("missing", "unavailable_reason"):
        fn = getattr(mod, name, None)
        if callable(fn):
            return fn()
    for name in ("available", "installed", "is_installed"):
        fn = getattr(mod, name, None)
        if callable(fn):
            return None if fn() else "the packet plant's ns-3 bindings are not installed"
    if importlib.util.find_spec("ns") is None:
        return "the ns-3 bindings (PyPI 'ns3') are not installed: the packet plant's optional install"
    return None


#: plant models that run on the wall clock (never a default of --plants)
REAL_TIME_PLANTS = ("linux",)


def plant_models() -> dict[str, str | None]:
    """Plant model -> None if it can run in this install, else why not (fluid, flows, packet, ...)."""
    from aqm_plant.params import MODELS

    out: dict[str, str | None] = {}
    for m in dict.fromkeys(("fluid", "flows", "packet") + tuple(MODELS)):
        if m not in MODELS:
            out[m] = f"aqm_plant has no model {m!r} in this version (models: {', '.join(MODELS)})"
        elif m == "packet":
            out[m] = _packet_missing()
        elif m == "linux":
            from aqm_plant.linux import missing

            out[m] = missing()
        else:
            out[m] = None
    return out


# ---------------------------------------------------------------------------- the sweep
@dataclass
class Stat:
    """Mean and spread (sample standard deviation) of a metric over seeds; NaN runs counted."""

    mean: float
    std: float
    n: int
    finite: int

    @classmethod
    def of(cls, values: Sequence[float | None]) -> "Stat":
        x = np.array([math.nan if v is None else float(v) for v in values], dtype=float)
        ok = x[np.isfinite(x)]
        if ok.size and np.all(ok == ok[0]):           # equal runs: no rounding noise as spread
            return cls(float(ok[0]), 0.0, int(x.size), int(ok.size))
        mean = float(np.mean(ok)) if ok.size else math.nan
        std = float(np.std(ok, ddof=1)) if ok.size > 1 else (0.0 if ok.size else math.nan)
        return cls(mean, std, int(x.size), int(ok.size))

    def text(self, spec: str = ".3g") -> str:
        if self.finite == 0:
            return "-"
        s = fmt(self.mean, spec)
        if self.finite > 1 and self.std > 0:
            s += f" ± {fmt(self.std, '.2g')}"
        if self.finite < self.n:
            s += f" ({self.finite}/{self.n})"
        return s


@dataclass
class Row:
    """One (case, controller, plant): the metrics over seeds."""

    case: str
    entry: str
    label: str
    plant: str
    seeds: list[int]
    metrics: dict[str, Stat]
    failed: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"case": self.case, "entry": self.entry, "label": self.label, "plant": self.plant,
                "seeds": self.seeds, "failed": self.failed,
                "metrics": {k: {"mean": s.mean, "std": s.std, "n": s.n, "finite": s.finite}
                            for k, s in self.metrics.items()}}


#: the table's columns: (metric, header, format)
COLUMNS = [("rise_time", "rise [s]", ".3g"), ("settling_time", "settling 2 % [s]", ".3g"),
           ("overshoot", "overshoot [%]", ".3g"), ("ise", "ISE [packets² s]", ".3g"),
           ("q_p5", "q p5", ".4g"), ("q_p50", "q p50", ".4g"), ("q_p95", "q p95", ".4g"),
           ("qdelay_p50", "delay p50 [s]", ".3g"), ("utilisation", "utilisation", ".4f"),
           ("signal_rate", "signals/packet", ".3g"), ("drops", "drops", ".3g"),
           ("timeouts", "timeouts", ".3g")]


@dataclass
class CompareResult:
    """Everything ``aqm compare`` computed (JSON-ready through :meth:`to_dict`)."""

    cases: list[str]
    entries: list[str]
    plants: list[str]
    seeds: list[int]
    durations: dict[str, float]
    transient: float
    designs: dict[str, dict[str, dict]]          # case -> entry -> {"values", "info"}
    rows: list[Row]
    traces: dict[tuple, dict]                    # (case, entry, plant, seed) -> decimated trace
    failures: list[dict]
    unavailable: dict[str, dict[str, str]]
    executor: str
    wall_seconds: float
    cells: dict[str, int]
    #: case -> {"nominal": [N, C, Tp, q0] the controller knows, "real": [N, C, Tp] of the plant}
    networks: dict[str, dict] = field(default_factory=dict)

    def row(self, case: str, entry: str, plant: str) -> Row | None:
        return next((r for r in self.rows if (r.case, r.entry, r.plant) == (case, entry, plant)), None)

    def to_dict(self) -> dict:
        return {"cases": self.cases, "entries": self.entries, "plants": self.plants, "seeds": self.seeds,
                "durations": self.durations, "transient": self.transient, "designs": self.designs,
                "rows": [r.to_dict() for r in self.rows], "failures": self.failures,
                "unavailable": self.unavailable, "executor": self.executor,
                "wall_seconds": self.wall_seconds, "cells": self.cells, "networks": self.networks}


def _case_values(case: Case, duration: float | None):
    from .stack_config import find_config, load_stack_config

    cfg = load_stack_config(find_config(case.config),
                            {PLANT_NODE: {"duration": float(duration or case.duration)}})
    return cfg.values


def compare(cases: Sequence[str], entries: Sequence[str], plants: Sequence[str], seeds: Sequence[int], *,
            duration: float | None = None, transient: float = 20.0, out: str | os.PathLike = "results/compare",
            executor=None, options: Mapping[str, Any] | None = None, fresh: bool = False,
            progress: Callable | None = None, trace_seeds: int = 1) -> CompareResult:
    """Run the comparison; every cell through :func:`aqm_bringup.runner.run_cells`.

    ``out``: the output directory (the cell cache is ``out/cells``); ``trace_seeds``:
    how many seeds' trajectories to keep for the figures; ``options``: entry
    options (``decay``: sigma [1/s]).
    """
    from aqm_plant.params import MODEL_VALUES

    from .runner import CellCache, LocalExecutor, run_cells

    start = time.perf_counter()
    cache = CellCache(Path(out) / "cells")
    own = executor is None
    executor = LocalExecutor() if own else executor
    options = dict(options or {})
    values = {c: _case_values(CASES[c], duration) for c in cases}
    try:
        # 1. designs
        dspecs, dkeys = [], []
        for c in cases:
            v = values[c]
            for e in entries:
                if not ENTRIES[e].applies(c):
                    continue
                dspecs.append({"entry": e, "tuner": v[TUNER_NODE], "controller": v[CONTROLLER_NODE],
                               "plant": v[PLANT_NODE], "options": options if e == "decay" else {}})
                dkeys.append((c, e))
        douts = run_cells(DESIGN_CELL, dspecs, executor=executor, cache=cache, fresh=fresh,
                          labels=[f"design {c} / {e}" for c, e in dkeys], progress=progress)
        designs: dict[str, dict[str, dict]] = {c: {} for c in cases}
        failures = []
        for (c, e), o in zip(dkeys, douts):
            if o.ok:
                designs[c][e] = o.result
            else:
                failures.append({"cell": o.label, "error": o.error, "traceback": o.traceback})
        # 2. loops
        lspecs, lkeys = [], []
        for c in cases:
            v = values[c]
            for e in entries:
                if e not in designs[c]:
                    continue
                ctl = {**v[CONTROLLER_NODE], **designs[c][e]["values"]}
                for plant in plants:
                    for seed in seeds:
                        pl = {**v[PLANT_NODE], **MODEL_VALUES.get(plant, {}), "model": plant, "seed": int(seed)}
                        lspecs.append({"values": {PLANT_NODE: pl, CONTROLLER_NODE: ctl, TUNER_NODE: v[TUNER_NODE]},
                                       "q_ref": float(v[TUNER_NODE]["q0"]),
                                       "transient_end": float(min(transient, 0.5 * pl["duration"])),
                                       "trace_points": 1000})
                        lkeys.append((c, e, plant, int(seed)))
        louts = run_cells(LOOP_CELL, lspecs, executor=executor, cache=cache, fresh=fresh,
                          labels=[f"{c} / {e} / {p} / seed {s}" for c, e, p, s in lkeys], progress=progress)
    finally:
        if own:
            executor.close()
    results, traces = {}, {}
    for key, o in zip(lkeys, louts):
        if o.ok:
            results[key] = o.result["metrics"]
            if key[3] in list(seeds)[:trace_seeds]:
                traces[key] = o.result["trace"]
        else:
            failures.append({"cell": o.label, "error": o.error, "traceback": o.traceback})
    rows = []
    for c in cases:
        for e in entries:
            if not ENTRIES[e].applies(c):
                continue
            for plant in plants:
                ms = [results.get((c, e, plant, int(s))) for s in seeds]
                got = [m for m in ms if m is not None]
                names = list(dict.fromkeys(k for m in got for k in m))
                rows.append(Row(c, e, ENTRIES[e].label, plant, [int(s) for s in seeds],
                                {k: Stat.of([m.get(k) for m in got]) for k in names},
                                failed=([f"seed {s}" for s, m in zip(seeds, ms) if m is None]
                                        if e in designs[c] else ["design"])))
    counts = {"design": len(douts), "loop": len(louts),
              "cached": sum(o.status == "cached" for o in [*douts, *louts]),
              "failed": sum(not o.ok for o in [*douts, *louts]),
              "compute_seconds": round(sum(o.compute_seconds for o in [*douts, *louts]), 1)}
    return CompareResult(list(cases), list(entries), list(plants), [int(s) for s in seeds],
                         {c: float(values[c][PLANT_NODE]["duration"]) for c in cases}, float(transient),
                         designs, rows, traces, failures, {}, getattr(executor, "description", ""),
                         time.perf_counter() - start, counts,
                         {c: {"nominal": [float(values[c][TUNER_NODE][k]) for k in ("N", "C", "Tp", "q0")],
                              "real": list(real_network(values[c][PLANT_NODE]))} for c in cases})


# ---------------------------------------------------------------------------- the command
def _names(text: str | None, known: Mapping[str, Any], what: str, default: Sequence[str]) -> list[str]:
    if text is None:
        return list(default)
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise ParameterError(f"--{what} is empty: give one or more of {', '.join(known)}")
    for i, n in enumerate(names):
        if what == "laws" and n in RENAMED_ENTRIES:
            print(f"aqm compare: --laws {n} is now {RENAMED_ENTRIES[n]} (the old name is deprecated)",
                  file=sys.stderr)
            n = names[i] = RENAMED_ENTRIES[n]
        if n not in known:
            raise ParameterError(f"--{what}: unknown {n!r}{did_you_mean(n, known)} (known: {', '.join(known)})")
    return list(dict.fromkeys(names))


def _seeds(text: str) -> list[int]:
    try:
        if "," in text:
            seeds = [int(s) for s in text.split(",") if s.strip()]
        else:
            n = int(text)
            if n < 1:
                raise ValueError
            seeds = list(range(1, n + 1))
    except ValueError:
        raise ParameterError(f"--seeds = {text!r}: give a count >= 1 (seeds 1..n) or a list like 1,2,7") from None
    if not seeds or any(s < 0 for s in seeds):
        raise ParameterError(f"--seeds = {text!r}: seeds must be >= 0")
    return list(dict.fromkeys(seeds))


def add_arguments(p: argparse.ArgumentParser, verb: str) -> None:
    p.add_argument("--cases", metavar="LIST", help=f"comma-separated cases (default all: {', '.join(CASES)})")
    p.add_argument("--laws", metavar="LIST",
                   help="comma-separated controllers (default: all this install can build: "
                        f"{', '.join(ENTRIES)})")
    p.add_argument("--plants", metavar="LIST",
                   help="comma-separated plant models (default: all this install can run: fluid, "
                        "flows, packet; linux, which runs in real time, only when named)")
    p.add_argument("--seeds", default="3", metavar="N|LIST", help="seeds 1..N, or a list (default 3)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="simulated seconds of every run (default: "
                        + ", ".join(f"{c.name} {c.duration:g} s" for c in CASES.values()) + ")")
    p.add_argument("--transient", type=float, default=20.0, metavar="S",
                   help="metrics 'after the transient' from this time on (default 20 s; at most half the run)")
    p.add_argument("--decay", type=float, metavar="SIGMA",
                   help="decay rate [1/s] of the decay-constrained design, which must hold on the "
                        "design network and on the real plant (default 0.6)")
    p.add_argument("--out", default="results/compare", metavar="DIR",
                   help="output directory: the cell cache (resume), figures (default results/compare)")
    p.add_argument("--fresh", action="store_true", help="recompute every cell (ignore the cache)")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the cells on a Dask distributed cluster (e.g. tcp://host:8786)")
    p.add_argument("--figures", metavar="DIR", help="where the PNGs go (default: --out)")
    p.add_argument("--doc", metavar="FILE", help="write the results document (e.g. docs/results.md)")
    p.add_argument("--no-plot", action="store_true", help="no figures")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")


def _resolve(args):
    models = plant_models()
    # the Linux plant runs in real time: only when --plants names it
    runnable = [m for m, why in models.items() if why is None and m not in REAL_TIME_PLANTS]
    plants = _names(args.plants, models, "plants", runnable)
    for m in plants:
        if models[m] is not None:
            raise ParameterError(f"--plants: {m!r} cannot run here: {models[m]}")
    avail = available_entries()
    entries = _names(args.laws, ENTRIES, "laws", [e for e, why in avail.items() if why is None])
    for e in entries:
        if avail[e] is not None:
            raise ParameterError(f"--laws: {e!r} cannot be built here: {avail[e]}")
    cases = _names(args.cases, CASES, "cases", list(CASES))
    seeds = _seeds(args.seeds)
    for name in ("duration", "transient", "decay"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ParameterError(f"--{name} = {v!r} is out of range: must be > 0")
    if args.decay is not None:             # and within the tuner's range of decay rates
        from aqm_tuner.params import TUNER_PARAMS

        validate(next(s for s in TUNER_PARAMS if s.name == "decay"), args.decay)
    if args.workers is not None and args.workers < 1:
        raise ParameterError(f"--workers = {args.workers!r} is out of range: must be >= 1")
    unavailable = {"plants": {m: why for m, why in models.items() if why is not None},
                   "laws": {e: why for e, why in avail.items() if why is not None}}
    return cases, entries, plants, seeds, unavailable


def _command(args, cases, entries, plants, seeds) -> str:
    """The command line that reproduces this run (every choice spelt out)."""
    parts = ["aqm compare", f"--cases {','.join(cases)}", f"--laws {','.join(entries)}",
             f"--plants {','.join(plants)}", f"--seeds {','.join(map(str, seeds))}"]
    for flag, value in (("--duration", args.duration), ("--transient", args.transient),
                        ("--decay", args.decay), ("--figures", args.figures), ("--doc", args.doc)):
        if value is not None:
            parts.append(f"{flag} {value:g}" if isinstance(value, float) else f"{flag} {value}")
    return " ".join(parts)


def run(args) -> int:
    from .compare_report import claims, plot_figures, results_table, write_doc
    from .runner import open_sweep, print_progress, say

    opened = open_sweep(args, _resolve)
    if opened is None:
        return 2
    (cases, entries, plants, seeds, unavailable), executor = opened
    say(f"== aqm compare: {len(cases)} cases x {len(entries)} controllers x {len(plants)} plants "
        f"({', '.join(plants)}) x {len(seeds)} seeds, on {executor.description}; cells cached in "
        f"{Path(args.out) / 'cells'}")
    for kind, why in unavailable.items():
        for name, reason in why.items():
            say(f"   not available: {kind[:-1]} {name}: {reason}")
    options = {"decay": args.decay} if args.decay is not None else {}
    with executor:
        res = compare(cases, entries, plants, seeds, duration=args.duration, transient=args.transient,
                      out=args.out, executor=executor, options=options, fresh=args.fresh,
                      progress=print_progress)
    res.unavailable = unavailable
    figures = [] if args.no_plot else plot_figures(res, args.figures or args.out)
    command = _command(args, cases, entries, plants, seeds)
    doc = write_doc(res, args.doc, figures, command) if args.doc else None
    if args.json:
        print(dumps({**res.to_dict(), "claims": [c.__dict__ for c in claims(res)],
                     "figures": [str(f) for f in figures], "doc": str(doc) if doc else None}))
    else:
        for c in cases:
            print(f"\n== {c}: {CASES[c].title}")
            print(results_table(res, c))
        print("\n== the paper's claims")
        for cl in claims(res):
            print(f"- {cl.claim}: {cl.verdict.upper()} — {cl.evidence}")
        for f in figures:
            print(f"   figure   {f}")
        if doc:
            print(f"   document {doc}")
    say(f"== {res.cells['design'] + res.cells['loop']} cells ({res.cells['cached']} cached, "
        f"{res.cells['failed']} failed), {res.wall_seconds:.1f} s wall; the cells took "
        f"{res.cells['compute_seconds']:.0f} s of worker time when they were computed")
    for f in res.failures:
        say(f"   FAILED {f['cell']}: {f['error']}")
    return 1 if res.failures else 0
