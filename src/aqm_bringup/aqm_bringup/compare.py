"""``aqm compare``: the paper's comparison, with the baselines as their authors specify them.

Cases (:data:`CASES`: the paper's example and its robustness scenario, the latter at
two hold times of its random values; each a stack config in ``config/``) x
controllers (:data:`ENTRIES`: the paper's published PID points, the tuner's designs,
Hollot's PI, PIE, RED) x plant models (:func:`plant_models`: those this install can
run) x seeds.  Two kinds of cells go through the sweep runner
(:mod:`aqm_bringup.runner`, cached in the output directory, local processes or a Dask
cluster):

1. a *design* cell per (case, controller): :func:`aqm_bringup.compare_designs.design_cell`
   turns the case's values into the controller's parameter values (and a linear analysis);
2. a *loop* cell per (case, controller, plant, seed): :func:`aqm_bringup.loop_cells.loop_cell`.

The rows (mean and spread over the seeds) are made from the cells' results;
:mod:`aqm_bringup.compare_report` turns them into the tables, the paper's claims
checked, the figures and ``docs/results.md``.  The cases, the controllers' catalogue
and the result types are :mod:`aqm_bringup.compare_defs`, which both read.

New designs and plants plug in there: an :class:`~aqm_bringup.compare_defs.Entry` and
its rule in :data:`aqm_bringup.compare_designs.DESIGNS`; its ``requires`` says whether
this install has what it needs; :func:`plant_models` lists the plant models of
``aqm_plant.params.MODELS`` that can run here (``packet`` when its ns-3 bindings are
installed).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
from aqm_common.jsonutil import dumps
from aqm_common.params import ParameterError, did_you_mean, validate

from .compare_defs import (CASES, COLUMNS, ENTRIES, RENAMED_ENTRIES, Case, CompareResult, Entry, Row, Stat,
                           network_box, real_network, segments)
from .compare_designs import (DECAY_SIGMA, DesignContext, boundary_gains, design_cell, design_options,
                              linear_analysis)

__all__ = ["Case", "Entry", "CASES", "ENTRIES", "COLUMNS", "plant_models", "available_entries",
           "design_cell", "design_options", "CompareResult", "Row", "Stat", "compare", "add_arguments", "run", "network_box",
           "real_network", "boundary_gains", "linear_analysis", "DesignContext", "DECAY_SIGMA",
           "RENAMED_ENTRIES"]

#: the design cell (:func:`aqm_bringup.compare_designs.design_cell`, by this module's name, which
#: ``aqm validate`` shares) and the loop cell
DESIGN_CELL = "aqm_bringup.compare:design_cell"
LOOP_CELL = "aqm_bringup.loop_cells:loop_cell"


def available_entries() -> dict[str, str | None]:
    """entry name -> None if this install can build it, else the reason."""
    return {name: e.requires() for name, e in ENTRIES.items()}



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


def _case_values(case: Case, duration: float | None):
    from .stack_config import find_config, load_stack_config

    cfg = load_stack_config(find_config(case.config),
                            {PLANT_NODE: {"duration": float(duration or case.duration)}})
    return cfg.values


def _scenario_facts(case: Case, plant: Mapping[str, Any], seeds: Sequence[int]) -> dict:
    """The hold time of a random scenario's values and its churn, averaged over the seeds; a
    step scenario's ``segments`` (``[t0, t1, N, C, Tp]`` each: :func:`compare_defs.segments`);
    none for a constant network."""
    from aqm_plant.scenarios import churn

    pl = {**plant, **case.plant}
    if pl["scenario"] == "steps":
        return {"segments": [[t0, t1, *net] for t0, t1, net in segments(pl)]}
    if pl["scenario"] != "paper_robustness":
        return {}
    per_seed = [churn({**pl, "seed": int(s)}, float(pl["duration"])) for s in seeds]
    return {"hold": float(pl["robust_resample_period"]),
            "pulse_period": float(min(pl["robust_N_period"], pl["robust_Tp_period"])),
            "duty": float(pl["robust_duty"]), "Tp_slew": float(pl.get("robust_Tp_slew", 0.0)),
            "rto": str(pl.get("packet_rto", "ns3")),
            **{k: sum(c[k] for c in per_seed) / len(per_seed) for k in per_seed[0]}}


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
                               "plant": v[PLANT_NODE], "options": design_options(c, e, options)})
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
                        # the case's plant values for its runs only (the designs do not know them);
                        # then what the model needs whatever the config says (linux: real time)
                        pl = {**v[PLANT_NODE], **CASES[c].plant, **MODEL_VALUES.get(plant, {}),
                              "model": plant, "seed": int(seed)}
                        # a self-tuning loop's tuner runs with its entry's values (a profile's)
                        tun = {**v[TUNER_NODE], **designs[c][e]["info"].get("tuner_values", {})}
                        spec = {"values": {PLANT_NODE: pl, CONTROLLER_NODE: ctl, TUNER_NODE: tun},
                                "q_ref": float(v[TUNER_NODE]["q0"]),
                                "transient_end": float(min(transient, 0.5 * pl["duration"])),
                                "trace_points": 1000}
                        if ENTRIES[e].adapt:
                            spec["adapt"] = True
                        lspecs.append(spec)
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
                              "real": list(real_network(values[c][PLANT_NODE]))} for c in cases},
                         {c: _scenario_facts(CASES[c], values[c][PLANT_NODE], seeds) for c in cases})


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
