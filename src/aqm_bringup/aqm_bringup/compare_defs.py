"""What ``aqm compare`` and its report share: the cases, the controllers' catalogue, the results.

The sweep (:mod:`aqm_bringup.compare`) makes a :class:`CompareResult` from the
cases (:data:`CASES`) and the controllers (:data:`ENTRIES`, whose design rules are
:mod:`aqm_bringup.compare_designs`); the report (:mod:`aqm_bringup.compare_report`)
only reads it.  Nothing here runs a design or a loop.

A new controller is an :class:`Entry` here and a design rule of the same name in
:data:`aqm_bringup.compare_designs.DESIGNS`; a new case is a :class:`Case`; a new
column of the tables a key of :func:`aqm_bringup.loop_cells.run_metrics` and a row
of :data:`COLUMNS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from aqm_common.text import fmt
from aqm_plant.scenarios import HOLD_DEFAULT, HOLD_PACKET, TP_SLEW_PACKET

__all__ = ["Case", "CASES", "Entry", "ENTRIES", "RENAMED_ENTRIES", "PHYSICAL", "network_box", "real_network",
           "calibration_path", "calibrations_missing", "Stat", "Row", "COLUMNS", "CompareResult", "segments",
           "SEGMENT_OFFSET"]


# ---------------------------------------------------------------------------- cases
@dataclass(frozen=True)
class Case:
    """One network scenario: a stack config and the simulated time of its runs [s].

    ``kind`` groups the cases a controller is built for (:attr:`Entry.cases`):
    ``example`` or ``robustness``; ``plant`` holds plant values set on top of the
    config for the runs only (the controllers are designed from the config as it is:
    the hold time of the robustness scenario is not something a controller knows);
    ``calibration`` names the file in ``config/calibration/`` (``aqm calibrate`` of the
    case's plant, told the case's network) that the ``packet`` profile is designed from.
    """

    name: str
    config: str
    title: str
    duration: float
    kind: str = ""
    plant: Mapping[str, Any] = field(default_factory=dict)
    calibration: str = ""

    def __post_init__(self) -> None:
        if not self.kind:
            object.__setattr__(self, "kind", self.name)


_ROBUSTNESS = ("the paper's robustness scenario: N, C, Tp random signals plus pulses around 45 flows, "
               "250 packets/s, 0.8 s; the controller knows N = 50, C = 300 packets/s, Tp = 0.7 s; "
               "q0 = 100 packets")

#: the physical robustness case's plant values (docs/plant.md, "Scenarios"): the draws held long enough
#: for flows to live many round trips, Tp slewing instead of jumping, and the senders' retransmission
#: timer as Linux sets it (ns-3's RFC 6298 timer fires spuriously at these round trips; docs/results.md)
PHYSICAL = {"robust_resample_period": HOLD_PACKET, "robust_Tp_slew": TP_SLEW_PACKET, "packet_rto": "linux"}

CASES = {
    "example": Case("example", "paper_example.yaml",
                    "the paper's example: designed for N = 50, C = 300 packets/s, Tp = 0.2 s; real "
                    "plant N = 40, C = 250 packets/s, Tp = 0.3 s; q0 = 100 packets; from an empty "
                    "queue", 100.0, calibration="packet_example.json"),
    "robustness": Case("robustness", "paper_robustness.yaml",
                       f"{_ROBUSTNESS}; the random values held {HOLD_DEFAULT:g} s (Simulink's Random "
                       "Number block)", 200.0, calibration="packet_robustness.json"),
    "robustness_slow": Case("robustness_slow", "paper_robustness.yaml",
                            f"{_ROBUSTNESS}; the physical case: the random values held {HOLD_PACKET:g} s "
                            f"(flows living many round trips), Tp slewing at most {TP_SLEW_PACKET:g} s/s, "
                            "the senders' retransmission timer as Linux's", 200.0, kind="robustness",
                            plant=PHYSICAL, calibration="packet_robustness_slow.json"),
    "steps": Case("steps", "steps.yaml",
                  "issue 17's step scenario: N 40 -> 60 flows at 60 s, C 250 -> 400 packets/s at "
                  "120 s, Tp 0.3 -> 0.5 s at 180 s; the controller knows only the first network "
                  "(40, 250, 0.3); q0 = 100 packets; from an empty queue", 240.0,
                  calibration="packet_example.json"),     # measured on its first segment's network
}

#: the per-segment metrics of a step scenario are taken this long after each step [s]
#: (issue 17: "after 10 s in each segment")
SEGMENT_OFFSET = 10.0


def segments(plant: Mapping[str, Any]) -> list[tuple[float, float, tuple[float, float, float]]]:
    """The constant stretches of a ``steps`` scenario: ``(t0, t1, (N, C, Tp))`` each [s]; one
    stretch over the run for any other scenario with a constant network (none for the random
    one)."""
    if plant["scenario"] == "paper_robustness":
        return []
    duration = float(plant["duration"])
    net = {k: float(plant[k]) for k in ("N", "C", "Tp")}
    changes: dict[float, dict[str, float]] = {}
    if plant["scenario"] == "steps":
        for k in ("N", "C", "Tp"):
            for t, v in zip(plant[f"step_{k}_times"], plant[f"step_{k}_values"]):
                changes.setdefault(float(t), {})[k] = float(v)
    out, t0 = [], 0.0
    for t in sorted(changes):
        if t >= duration:
            break
        if t > t0:
            out.append((t0, t, (net["N"], net["C"], net["Tp"])))
        net.update(changes[t])
        t0 = t
    out.append((t0, duration, (net["N"], net["C"], net["Tp"])))
    return out


def network_box(plant: Mapping[str, Any], tuner: Mapping[str, Any]) -> list[list[float]]:
    """The (N, C, Tp) ranges the robust design covers for a case.

    Constant network: from the nominal (tuner) to the real (plant) values; ``steps``: from the
    nominal to every value the steps take.  ``paper_robustness``: mean - 2 std to mean +
    amplitude + 2 std of each
    quantity (std = sqrt(variance)), the range the scenario stays in ~95 % of
    the time; N, C at least 1, Tp at least 0.
    """
    if plant["scenario"] == "steps":
        nets = [n for _, _, n in segments(plant)]
        return [[min([float(tuner[k])] + [n[i] for n in nets]), max([float(tuner[k])] + [n[i] for n in nets])]
                for i, k in enumerate(("N", "C", "Tp"))]
    if plant["scenario"] != "paper_robustness":
        return [sorted([float(tuner[k]), float(plant[k])]) for k in ("N", "C", "Tp")]
    box = []
    for k, floor in (("N", 1.0), ("C", 1.0), ("Tp", 0.0)):
        mean, std = plant[f"robust_{k}_mean"], math.sqrt(plant[f"robust_{k}_variance"])
        amp = plant[f"robust_{k}_amplitude"]
        box.append([max(floor, mean + min(0.0, amp) - 2 * std), mean + max(0.0, amp) + 2 * std])
    return box


def real_network(plant: Mapping[str, Any]) -> tuple[float, float, float]:
    """The real plant's (N, C, Tp): as configured, or the scenario's means (``steps``: the
    time average over the run)."""
    if plant["scenario"] == "paper_robustness":
        return tuple(float(plant[f"robust_{k}_mean"]) for k in ("N", "C", "Tp"))
    if plant["scenario"] == "steps":
        segs = segments(plant)
        span = sum(t1 - t0 for t0, t1, _ in segs)
        return tuple(sum((t1 - t0) * n[i] for t0, t1, n in segs) / span for i in range(3))
    return float(plant["N"]), float(plant["C"]), float(plant["Tp"])


# ---------------------------------------------------------------------------- controllers
@dataclass(frozen=True)
class Entry:
    """A controller of the comparison: its name, label, the case kinds it belongs to.

    ``requires() -> None | reason`` says whether this install can build it.  Its
    design rule is :data:`aqm_bringup.compare_designs.DESIGNS` [name].
    """

    name: str
    label: str
    requires: Callable[[], str | None] = lambda: None
    #: the case kinds (:attr:`Case.kind`) it belongs to (None: every case)
    cases: tuple[str, ...] | None = None
    #: the loop runs with the tuner's self-tuning on (issue 17: the in-process adaptive loop)
    adapt: bool = False

    def applies(self, case: str) -> bool:
        kind = CASES[case].kind if case in CASES else case
        return self.cases is None or kind in self.cases


ENTRIES: dict[str, Entry] = {e.name: e for e in [
    Entry("paper_optimum", "paper's optimum (r1 = 3.15)"),
    Entry("paper_remark", "paper's remark point (r1 = 1)"),
    Entry("paper_boundary", "paper's slice r1 = 3.15, boundary point"),
    Entry("paper_optimum_known", "paper's optimum point at the known network", cases=("robustness",)),
    Entry("paper_boundary_known", "paper's boundary point at the known network", cases=("robustness",)),
    Entry("optimum", "certified optimum (derived)"),
    Entry("optimum_paper", "certified optimum (paper coefficients)"),
    Entry("decay", "decay-constrained optimum (design and real network)", cases=("example",)),
    Entry("robust", "robust design (box)"),
    Entry("adaptive", "certified optimum, self-tuning (adapt)",
          cases=("steps", "robustness"), adapt=True),
    Entry("adaptive_packet", "packet profile, self-tuning (adapt)", cases=("steps", "robustness"), adapt=True),
    Entry("pi_hollot", "Hollot's PI (crossover at the TCP pole)"),
    Entry("pi_hollot_pm", "Hollot's PI (published phase margin)"),
    Entry("pie", "PIE (RFC 8033 defaults)"),
    Entry("pie_tuned", "PIE (tuned)"),
    Entry("red", "RED (set for the case)"),
    Entry("packet", "packet profile (calibrated, noise-aware)", requires=lambda: calibrations_missing()),
]}


def calibration_path(name: str):
    """The file ``name`` in ``config/calibration/`` (the source tree's, else an installed one), or None."""
    from .stack_config import config_dirs

    for d in config_dirs():
        f = d / "calibration" / name
        if f.is_file():
            return f
    return None


def calibrations_missing() -> str | None:
    """Why the ``packet`` profile cannot be built here (a case's calibration file is missing), or None."""
    missing = [c.calibration for c in CASES.values() if c.calibration and calibration_path(c.calibration) is None]
    if missing:
        return ("the calibration files " + ", ".join(missing) + " are not in config/calibration/ "
                "(`aqm calibrate` writes them: docs/tuning.md, section 16.7)")
    return None

#: the controller names before 0.3 ("seed" meant the paper): still accepted by --laws, with a warning
RENAMED_ENTRIES = {old: old.replace("seed_", "paper_", 1) for old in (
    "seed_optimum", "seed_remark", "seed_boundary", "seed_optimum_known", "seed_boundary_known")}


# ---------------------------------------------------------------------------- the results
@dataclass
class Stat:
    """Mean and spread (sample standard deviation) of a metric over seeds; NaN runs counted;
    the largest value (``max``, NaN when none is finite)."""

    mean: float
    std: float
    n: int
    finite: int
    max: float = math.nan

    @classmethod
    def of(cls, values: Sequence[float | None]) -> "Stat":
        x = np.array([math.nan if v is None else float(v) for v in values], dtype=float)
        ok = x[np.isfinite(x)]
        if ok.size and np.all(ok == ok[0]):           # equal runs: no rounding noise as spread
            return cls(float(ok[0]), 0.0, int(x.size), int(ok.size), float(ok[0]))
        mean = float(np.mean(ok)) if ok.size else math.nan
        std = float(np.std(ok, ddof=1)) if ok.size > 1 else (0.0 if ok.size else math.nan)
        return cls(mean, std, int(x.size), int(ok.size), float(np.max(ok)) if ok.size else math.nan)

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
                "metrics": {k: {"mean": s.mean, "std": s.std, "n": s.n, "finite": s.finite, "max": s.max}
                            for k, s in self.metrics.items()}}


#: the table's columns: (metric, header, format)
COLUMNS = [("rise_time", "rise [s]", ".3g"), ("settling_time", "settling 2 % [s]", ".3g"),
           ("overshoot", "overshoot [%]", ".3g"), ("ise", "ISE [packets² s]", ".3g"),
           ("ise_after", "ISE after the transient [packets² s]", ".3g"),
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
    #: case -> the scenario's facts (random: ``hold`` [s] and its churn, :func:`aqm_plant.scenarios.churn`;
    #: steps: ``segments``, [t0, t1, N, C, Tp] each)
    scenarios: dict[str, dict] = field(default_factory=dict)

    def row(self, case: str, entry: str, plant: str) -> Row | None:
        return next((r for r in self.rows if (r.case, r.entry, r.plant) == (case, entry, plant)), None)

    def to_dict(self) -> dict:
        return {"cases": self.cases, "entries": self.entries, "plants": self.plants, "seeds": self.seeds,
                "durations": self.durations, "transient": self.transient, "designs": self.designs,
                "rows": [r.to_dict() for r in self.rows], "failures": self.failures,
                "unavailable": self.unavailable, "executor": self.executor,
                "wall_seconds": self.wall_seconds, "cells": self.cells, "networks": self.networks,
                "scenarios": self.scenarios}
