"""``aqm simulate`` and ``aqm run``: the closed loop, in-process or over ROS.

Both read the same stack config (``config/*.yaml``, one ``ros__parameters``
section per node), print the tuning table of every design of the run and the
closed-loop metrics (or one JSON object with ``--json``), and write PNG plots of
q(t), p(t), W(t).  ``aqm run`` also records every topic to an MCAP file and, in
lockstep mode, checks the ROS trajectory against the in-process simulation.

Every input is checked before anything starts or is written: the config and the
``--set`` values with the nodes' own rules, each flag against its parameter's
range, the run's length, the retune event (with the tuner's own refusal rule),
the output directory and the domain id.  A refusal is one line on stderr naming
the value and the allowed range, and exit status 2.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
from aqm_common.jsonutil import dumps
from aqm_common.params import ParameterError, parse_value_text, validate
from aqm_common.text import fmt, table

from .stack_config import shown
from aqm_plant.params import MODELS

SCENARIO_CASES = {"paper_robustness": "paper_robustness.yaml"}


class ParameterFlag(NamedTuple):
    """A flag that sets one node parameter: its value is read as ``--set node.name=VALUE``
    (and ``-p name:=VALUE``) reads it; ``{param}`` in ``help`` stands for ``node.name``."""

    node: str
    name: str
    metavar: str
    help: str


#: the flags of both verbs that set one node parameter
PARAMETER_FLAGS = {
    "--duration": ParameterFlag(PLANT_NODE, "duration", "S", "simulated seconds ({param})"),
    "--scenario": ParameterFlag(
        PLANT_NODE, "scenario", "NAME",
        "plant scenario (constant | steps | paper_robustness); 'paper_robustness' without --config "
        "runs the paper's robustness case, config/paper_robustness.yaml"),
    "--model": ParameterFlag(
        PLANT_NODE, "model", "NAME",
        f"plant model: {' | '.join(MODELS)} ({{param}}; packet = ns-3, installed on first use; linux = "
        "kernel TCP in real time, needs root, /dev/net/tun and gcc)"),
    "--law": ParameterFlag(CONTROLLER_NODE, "law", "NAME",
                           "control law: pid | pi_hollot | pie | red ({param})"),
    "--seed": ParameterFlag(PLANT_NODE, "seed", "INT", "random seed ({param})"),
}
#: ``aqm run``'s own
RUN_PARAMETER_FLAGS = {
    "--real-time-factor": ParameterFlag(
        PLANT_NODE, "real_time_factor", "K",
        "0 = lockstep (default: as in the config), 1 = wall clock, K > 1 = K times faster ({param})"),
}
#: the retune event's values: flag -> the tuner's parameter
RETUNE_FLAGS = {"--N": "N", "--C": "C", "--Tp": "Tp"}
#: most loops of ``aqm run --loops K`` (three processes each without --single-process)
MAX_LOOPS = 32


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def _add_parameter_flags(p: argparse.ArgumentParser, flags: dict[str, ParameterFlag]) -> None:
    for flag, f in flags.items():
        p.add_argument(flag, metavar=f.metavar, help=f.help.format(param=f"{f.node}.{f.name}"))


def add_arguments(p: argparse.ArgumentParser, verb: str) -> None:
    p.add_argument("--config", metavar="FILE",
                   help="stack parameter file (default: config/paper_example.yaml; a bare name "
                        "is looked up in config/)")
    p.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                   help="override one parameter, e.g. --set aqm_plant.N=45 (repeatable; the value "
                        "read as ROS reads -p PARAM:=VALUE)")
    _add_parameter_flags(p, PARAMETER_FLAGS)
    _add_design_flags(p)
    p.add_argument("--out", metavar="DIR", help="output directory (default: results/<verb>-<time>)")
    p.add_argument("--no-plot", action="store_true", help="do not write plots")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    p.add_argument("--transient", metavar="S",
                   help="steady-state metrics over t >= S (default: from the 2 %% settling time, or "
                        "from half the run when the loop settles only in its last quarter or never)")
    p.add_argument("--retune-at", metavar="T",
                   help="at simulated time T, retune the tuner for --N/--C/--Tp (over ROS: a "
                        "SetParameters call; in lockstep the plant waits at T for the new gains)")
    p.add_argument("--adapt", action="store_true",
                   help="self-tuning: the tuner estimates N, C, Tp from the plant's telemetry and "
                        "retunes by itself (aqm_tuner.adapt = true; over ROS in lockstep the tuner "
                        "holds the plant at each decision, so the run equals the in-process loop)")
    p.add_argument("--N", metavar="FLOWS", help="retune event: number of flows")
    p.add_argument("--C", metavar="PKTS_PER_S", help="retune event: capacity [packets/s]")
    p.add_argument("--Tp", metavar="S", help="retune event: propagation delay [s]")
    if verb == "simulate":
        p.add_argument("--no-tune", action="store_true",
                       help="use the controller's gains from the config instead of the tuner's design")
    else:
        _add_parameter_flags(p, RUN_PARAMETER_FLAGS)
        p.add_argument("--domain-id", metavar="ID", help="ROS_DOMAIN_ID (default: random)")
        p.add_argument("--share-network", action="store_true",
                       help="stay in this network namespace (default: a private loopback-only one "
                            "when possible, so DDS traffic never leaves the machine)")
        p.add_argument("--no-compare", action="store_true",
                       help="skip the in-process reference simulation after a lockstep run")
        p.add_argument("--single-process", action="store_true",
                       help="run the three nodes in this process on one executor (as aqm_stack does) "
                            "instead of three processes: the same topics and trajectory, a faster "
                            "start-up and loop (docs/performance.md)")
        p.add_argument("--loops", metavar="K",
                       help=f"K loops side by side, in the namespaces /router1 .. /routerK (1 to "
                            f"{MAX_LOOPS}; default 1, no namespace), one recording of all their topics")


def _add_design_flags(p: argparse.ArgumentParser) -> None:
    """``--profile`` and ``--calibration``: the tuner's design as ``aqm design`` makes it (issue 16)."""
    from aqm_tuner.profiles import PROFILES

    p.add_argument("--profile", choices=tuple(PROFILES), default=None,
                   help="a named design (aqm_tuner.profiles): its tuner and controller values, before the "
                        "config's --set values (e.g. packet: for real TCP)")
    p.add_argument("--calibration", metavar="FILE.json", default=None,
                   help="a calibration file of `aqm calibrate` for the tuner (aqm_tuner.calibration_file: "
                        "the design is for the network the router measured, with the gain, delay and "
                        "noise measured)")


def _design_overrides(args) -> list[tuple[str, str]]:
    """(origin, ``node.param=value``) of ``--profile`` and ``--calibration``."""
    from aqm_tuner.profiles import profile

    out = []
    name = getattr(args, "profile", None)
    if name:
        pr = profile(name)
        for node, values in ((TUNER_NODE, pr.tuner), (CONTROLLER_NODE, pr.controller)):
            out += [(f"--profile {name}", f"{node}.{k}={v!r}" if not isinstance(v, str) else f"{node}.{k}={v}")
                    for k, v in values.items()]
    if getattr(args, "calibration", None):
        # absolute: the nodes of `aqm run` need not share this directory
        out.append((f"--calibration {shown(args.calibration)}",
                    f"{TUNER_NODE}.calibration_file={os.path.abspath(args.calibration)}"))
    return out


def _overrides(args) -> list[tuple[str, str]]:
    """(origin, ``node.param=value``) for ``--profile``, ``--calibration``, every ``--set`` and every
    parameter flag (the later win)."""
    out = _design_overrides(args) + [(f"--set {shown(text)}", text) for text in args.set]
    if getattr(args, "adapt", False):
        out.append(("--adapt", f"{TUNER_NODE}.adapt=true"))
    for flag, f in {**PARAMETER_FLAGS, **RUN_PARAMETER_FLAGS}.items():
        raw = getattr(args, _dest(flag), None)
        if raw is not None:
            out.append((f"{flag} {shown(raw)}", f"{f.node}.{f.name}={raw}"))
    return out


def _number(flag: str, raw: str) -> float:
    """A flag's numeric value, read as ROS reads a parameter value."""
    try:
        value = parse_value_text(raw)
    except ParameterError as exc:
        raise ParameterError(f"{flag} {raw!r}: {exc}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{flag} = {raw!r} is not a number")
    return value


def _retunes(args, config) -> list[tuple[float, dict[str, float]]]:
    """The ``--retune-at T --N .. --C .. --Tp ..`` event, if any, checked as the tuner would.

    T must lie inside the run; the values must pass the tuner's parameter table and
    its refusal rule (:func:`aqm_tuner.params.check`) on the tuner's values after
    the change, so a retune the tuner would refuse is refused before anything starts.
    """
    from aqm_tuner.params import TUNER_PARAMS

    from .stack_config import cross_check

    given = {flag: getattr(args, _dest(flag)) for flag in RETUNE_FLAGS if getattr(args, _dest(flag)) is not None}
    if args.retune_at is None:
        if given:
            raise ParameterError(f"{', '.join(given)} set a retune event and need --retune-at T")
        return []
    if not given:
        raise ParameterError("--retune-at needs at least one of --N, --C, --Tp")
    if config.tuner["adapt"]:
        raise ParameterError("--retune-at with the tuner's adapt = true: the self-tuning tuner "
                             "retunes by itself (drop --retune-at, or --adapt / adapt: true)")
    at = float(_number("--retune-at", args.retune_at))
    duration = float(config.plant["duration"])
    if not (math.isfinite(at) and 0 < at < duration):
        raise ParameterError(f"--retune-at = {shown(args.retune_at)} s is out of range: must be in "
                             f"(0, {duration:g}) s, inside the run (duration = {duration:g} s)")
    specs = {s.name: s for s in TUNER_PARAMS}
    values, errors = {}, []
    for flag, raw in given.items():
        name = RETUNE_FLAGS[flag]
        try:
            values[name] = validate(specs[name], parse_value_text(raw), ros_types=True)
        except ParameterError as exc:
            errors.append(f"{exc} ({flag} {shown(raw)})")
    if errors:
        raise ParameterError("; ".join(errors))
    label = " ".join(f"{flag} {shown(raw)}" for flag, raw in given.items())
    try:
        cross_check(TUNER_NODE, {**config.tuner, **values})
    except ParameterError as exc:
        raise ParameterError(f"the retune {label} would be refused by the tuner: {exc}") from None
    return [(at, values)]


def _transient(args, config) -> float | None:
    """``--transient S``: a number in [0, duration - sample_period) [s], or None (the settling-time rule)."""
    if args.transient is None:
        return None
    value = float(_number("--transient", args.transient))
    duration = float(config.plant["duration"])
    if not (math.isfinite(value) and 0 <= value < duration - config.plant["sample_period"]):
        raise ParameterError(f"--transient = {shown(args.transient)} s is out of range: must be in "
                             f"[0, {duration - config.plant['sample_period']:g}) s, so that the window "
                             f"holds two samples of the run (duration = {duration:g} s)")
    return value


def _loops(args) -> int:
    """``--loops K``: an integer in [1, MAX_LOOPS] (1 when not given)."""
    raw = getattr(args, "loops", None)
    if raw is None:
        return 1
    value = _number("--loops", raw)
    if not isinstance(value, int) or not 1 <= value <= MAX_LOOPS:
        raise ParameterError(f"--loops = {shown(raw)} is out of range: must be an integer in "
                             f"[1, {MAX_LOOPS}]")
    return value


def _domain_id(args) -> int:
    """``--domain-id`` (an integer in the range :func:`aqm_common.rosenv.ros_environment`
    accepts), else the project's one rule (:func:`aqm_common.rosenv.choose_domain_id`:
    ``$AQM_DOMAIN_ID`` or a random id)."""
    from aqm_common.rosenv import choose_domain_id, ros_environment

    if args.domain_id is None:
        try:
            return choose_domain_id(None)
        except ValueError as exc:
            raise ParameterError(f"{exc} ($AQM_DOMAIN_ID)") from None
    value = _number("--domain-id", args.domain_id)
    if not isinstance(value, int):
        raise ParameterError(f"--domain-id = {shown(args.domain_id)} is not an integer: must be an integer "
                             "in [0, 101]")
    try:
        ros_environment(value, "", base={})
    except ValueError as exc:
        raise ParameterError(f"{exc} (--domain-id {shown(args.domain_id)})") from None
    return value


def _load(args, verb: str):
    """The validated config (a run of 2 to MAX_LOOP_SAMPLES samples) and the retune events;
    nothing is started or written."""
    from .closed_loop import check_loop_duration
    from .stack_config import DEFAULT_CONFIG, find_config, load_stack_config

    name = args.config
    if name is None:
        name = SCENARIO_CASES.get(args.scenario or "", DEFAULT_CONFIG)
    overrides = _overrides(args)
    if args.duration is not None:
        # a numeric --duration is judged by the loop's range, not the plant node's [0, 1e9]
        # with its "0 = run until stopped", which these verbs refuse themselves (issue 18)
        try:
            value = parse_value_text(args.duration)
        except ParameterError:
            value = None
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            flag = f"--duration {shown(args.duration)}"
            plant = load_stack_config(find_config(name), [o for o in overrides if o[0] != flag]).plant
            try:
                check_loop_duration({**plant, "duration": float(value)}, verb)
            except ParameterError as exc:
                raise ParameterError(f"{exc} ({flag})") from None
    config = load_stack_config(find_config(name), overrides)
    try:
        check_loop_duration(config.plant, verb)
    except ParameterError as exc:
        raise ParameterError(f"{exc} ({'--duration ' + shown(args.duration) if args.duration else config.path})") \
            from None
    retunes = _retunes(args, config)
    _transient(args, config)
    return config, retunes


#: what a node without a section in the config runs on, for the note below
_DEFAULTS_SHOWN = {TUNER_NODE: ("N", "C", "Tp", "q0"), PLANT_NODE: ("N", "C", "Tp", "model"),
                   CONTROLLER_NODE: ("law", "kp", "ki", "kd", "q_ref")}


def _say_unconfigured(config) -> None:
    """A note on stderr for each node the config file has no section for (issue 18: a config
    without a tuner section ran on the tuner's built-in defaults without a word)."""
    for node in config.unconfigured:
        shown_values = ", ".join(f"{k} = {config.values[node][k]!r}" for k in _DEFAULTS_SHOWN[node])
        print(f"note: {config.path} has no section for {node} (a 'ros__parameters' mapping under "
              f"{node}, /{node} or /**/{node}): it runs on its built-in defaults ({shown_values}, ...)"
              + (" and the command line's values" if config.overrides.get(node) else ""),
              file=sys.stderr, flush=True)


def _out_dir(args, verb: str) -> Path:
    if args.out:
        return Path(args.out)
    return Path("results") / f"{verb}-{time.strftime('%Y%m%d-%H%M%S')}"


def _make_out_dir(path: Path) -> Path:
    """Create the output directory (and its parents) and prove it writable; ParameterError if not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ParameterError(f"--out {str(path)!r}: cannot write there: {exc.strerror or exc}") from None
    return path


def _q_ref(trace, config, tuned: bool) -> float:
    """The set point the metrics, the plots and the report refer to (both verbs).

    The controller's own ``q_ref`` at the end of the run, from its state in the
    trace (``ctl.q_ref``); for a law whose state has none, the ``q_ref`` it started
    with: the tuner's q0 when the tuner pushed (``tuned`` and ``auto_push``), else
    the configured one.
    """
    import numpy as np

    if "ctl.q_ref" in trace:
        col = trace["ctl.q_ref"]
        finite = col[np.isfinite(col)]
        if finite.size:
            return float(finite[-1])
    if tuned and config.tuner["auto_push"]:
        return float(config.tuner["q0"])
    return float(config.controller["q_ref"])


def _metrics(trace, q_ref: float, transient: float | None = None) -> dict[str, float]:
    from .metrics import loop_metrics

    mark_rate = None
    if "p_applied" in trace and "arrival_rate" in trace:
        mark_rate = trace["p_applied"] * trace["arrival_rate"]
    return loop_metrics(trace["t"], trace["q"], q_ref, p=trace["p"],
                        utilisation=trace["utilisation"] if "utilisation" in trace else None,
                        mark_rate=mark_rate, drops=trace["drops"] if "drops" in trace else None,
                        transient_end=transient)


def _window(metrics: dict, transient: float | None) -> tuple:
    """The extra row that says which steady-state window the metrics used."""
    from .metrics import window_rule

    rule = window_rule(metrics, transient)
    return ("window", {"from": metrics["transient_end"], "samples": int(metrics["window_samples"]),
                       "rule": rule.rsplit(", ", 1)[-1]}, rule)


def _designs(trace) -> list[dict[str, Any]]:
    """Every design of a run, in order, with the time its gains went live (both verbs).

    ``seen_at``: the simulated time the design appeared (in-process: the retune's
    sample; over ROS: the last /clock when the tuner's result was recorded) [s];
    ``live_from``: the first sample at or after it at which the controller ran the
    design's three gains [s] (None if it never did, e.g. a push that did not land).
    """
    import numpy as np

    out = []
    t = trace["t"]
    gains = (np.stack([trace[k] for k in ("ctl.kp", "ctl.ki", "ctl.kd")], axis=1)
             if all(k in trace for k in ("ctl.kp", "ctl.ki", "ctl.kd")) else None)
    whys = list(getattr(trace, "whys", [])) + [""] * len(trace.designs)
    for (seen, design), why in zip(trace.designs, whys):
        seen = float(seen) if seen is not None and math.isfinite(seen) else 0.0
        live = seen
        if gains is not None:
            g = design["gains"]
            hit = np.flatnonzero((t >= seen) & np.all(gains == [g["Kp"], g["Ki"], g["Kd"]], axis=1))
            live = float(t[hit[0]]) if hit.size else math.nan
        out.append({"seen_at": seen, "live_from": live, "why": why, "design": design})
    return out


def _event_json(ev) -> dict[str, Any]:
    return {"at": ev.at, "applied_at": ev.applied_at, "event": ev.label, "values": ev.values,
            "outcome": ev.outcome}


def _header(config, verb: str) -> list[str]:
    from aqm_tuner.params import calibrated_values

    pl, told = config.plant, config.tuner
    tu = calibrated_values(told)          # a calibration file's network, if the tuner has one
    cal = (f"; calibration {told['calibration_file']}: the network "
           + ("the router measured" if told["calibration_network"] == "measured" else "as told")
           if told.get("calibration_file") else "")
    mode = ("lockstep" if pl["real_time_factor"] == 0 else f"real-time factor {pl['real_time_factor']:g}")
    return [
        f"== aqm {verb}: {config.path} ({pl['duration']:g} s simulated"
        + (f", {mode})" if verb == "run" else ")"),
        f"   tuner designs for  N = {tu['N']:.4g}, C = {tu['C']:.4g} packets/s, Tp = {tu['Tp']:.4g} s, "
        f"q0 = {tu['q0']:g} packets ({tu['coefficients']} coefficients, sample period "
        f"{tu['sample_period']:g} s{cal})",
        f"   real plant         N = {pl['N']:g}, C = {pl['C']:g} packets/s, Tp = {pl['Tp']:g} s "
        f"({pl['model']} model, scenario {pl['scenario']})",
    ]


def _report(config, q_ref: float, designs: list, metrics: dict, extra_rows: list, outputs: dict,
            as_json: bool, events: list) -> None:
    from .metrics import metrics_rows
    from aqm_tuner.report import design_table

    if as_json:
        doc = {"config": str(config.path), "design": designs[0]["design"] if designs else None,
               "designs": designs, "q_ref": q_ref, "metrics": metrics, "events": events,
               "outputs": {k: str(v) for k, v in outputs.items()}}
        doc.update({k: v for k, v, *_ in extra_rows if k is not None})
        print(dumps(doc))
        return
    for i, d in enumerate(designs):
        if i == 0:
            print("\n== tuning (controller gains pushed by the tuner)")
        else:
            live = d["live_from"]
            kind = "adaptive retune" if d.get("why", "").startswith("adaptive") else "retune"
            print(f"\n== design {i + 1} ({kind}; seen at t = {d['seen_at']:g} s, "
                  + (f"gains live from t = {live:g} s)" if math.isfinite(live) else "its gains never went live)"))
            if kind == "adaptive retune":
                print(f"   {d['why']}")
        print(design_table(d["design"]))
    window = next((text for name, _, text in extra_rows if name == "window"), None)
    print(f"\n== closed loop (q_ref = {q_ref:g} packets; steady state over "
          + (window if window else f"t >= {fmt(metrics['transient_end'])} s") + ")")
    print(table(metrics_rows(metrics), header=("metric", "value", "unit")))
    for name, value, text in extra_rows:
        if name == "window":
            continue
        if name == "paper_comparison":
            print(f"\n== {text}")
            print(table([(r["controller"], r["Kp"], r["Ki"], r["Kd"], r["psi"], r["settling_time"],
                          r["overshoot"], r["ise"], r["q_p5"], r["q_p95"]) for r in value],
                        header=("controller", "Kp", "Ki", "Kd", "Psi", "settling [s]", "overshoot [%]",
                                "ISE", "q p5", "q p95")))
            continue
        print(f"\n== {text}")
    if outputs:
        print("\n== outputs")
        for k, v in outputs.items():
            print(f"   {k:<10} {v}")


def _event_rows(events, designs) -> list:
    """One report line per retune event, with the time the next design went live."""
    rows = []
    lives = [d["live_from"] for d in designs[1:]]
    for ev in events:
        accepted = ev.outcome == "accepted"
        live = lives.pop(0) if accepted and lives else math.nan
        rows.append((None, ev.outcome,            # in JSON: "events"
                     f"event at t = {ev.applied_at:.2f} s ({ev.label}): {ev.outcome}"
                     + (f"; new gains live from t = {live:.2f} s" if math.isfinite(live) else "")))
    return rows


def _ensure_packet_plant(config) -> None:
    """``model = packet``: install ns-3 on first use (before ``aqm run`` leaves the network);
    ``model = linux``: refuse, before anything starts, where it cannot run (and build its helper)."""
    if config.plant["model"] == "packet":
        from aqm_plant.packet_ns3 import ensure

        ensure(install_missing=True)
    elif config.plant["model"] == "linux":
        from aqm_plant.linux import LinuxUnavailable, missing
        from aqm_plant.linux_net import NetworkError, build_helper

        why = missing()
        if why is not None:
            raise LinuxUnavailable(why)
        try:
            build_helper()
        except NetworkError as exc:
            raise LinuxUnavailable(str(exc)) from None


def run(args) -> int:
    if args.verb == "simulate":
        return _simulate(args)
    return _run(args)


def _simulate(args) -> int:
    from .closed_loop import simulate
    from .loop_figures import plot_loop

    config, retunes = _load(args, "simulate")
    _say_unconfigured(config)
    _ensure_packet_plant(config)
    out = None if args.no_plot else _make_out_dir(_out_dir(args, "simulate"))
    if not args.json:
        print("\n".join(_header(config, "simulate")))
    res = simulate(config, tune=not args.no_tune, retunes=retunes)
    q_ref = _q_ref(res.trace, config, tuned=not args.no_tune)
    transient = _transient(args, config)
    metrics = _metrics(res.trace, q_ref, transient)
    designs = _designs(res.trace)
    outputs = {}
    if out is not None:
        for i, path in enumerate(plot_loop(res.trace, q_ref, out / "loop.png",
                                           title=f"aqm simulate: {config.path.name}",
                                           events=_marks(res.events))):
            outputs["plot" if i == 0 else "network"] = path
    extra = [_window(metrics, transient),
             ("wall_seconds", res.seconds, f"simulated {len(res.trace)} samples in {res.seconds:.2f} s wall")]
    extra += _event_rows(res.events, designs)
    extra += _paper_rows(config, res.design)
    _report(config, q_ref, designs, metrics, extra, outputs, args.json, [_event_json(e) for e in res.events])
    return 0


def _marks(events) -> list[tuple[float, str]]:
    return [(ev.applied_at, "retune") for ev in events if math.isfinite(ev.applied_at)]


def _run(args) -> int:
    from aqm_common.rosenv import reexec_in_private_netns

    # every check before anything starts (and before the re-exec below, which repeats them)
    config, retunes = _load(args, "run")
    loops = _loops(args)
    if loops > 1 and config.tuner["adapt"]:
        raise ParameterError(f"--loops = {loops} with the tuner's adapt = true: a self-tuning run is one "
                             "loop (drop --loops, or --adapt / adapt: true)")
    _ensure_packet_plant(config)
    domain = _domain_id(args)
    out = _make_out_dir(_out_dir(args, "run").resolve())
    if not args.share_network:
        # a private loopback-only network namespace, so discovery never leaves the machine;
        # the run there writes into the directory made here (issue 18: without --out the
        # re-executed run chose a new results/run-<time> and left this one empty)
        argv = list(args.argv) if args.out else [*args.argv, "--out", str(out)]
        reexec_in_private_netns([sys.executable, "-m", "aqm_bringup.cli", *argv])
    return _start_run(args, config, retunes, domain, out, loops)


def _start_run(args, config, retunes, domain: int, out: Path, loops: int = 1) -> int:
    """Start the stack (the inputs are checked), record, report."""
    from aqm_common.rosenv import ros_environment

    from .orchestrate import RunFailed, Session, StackRun, retune_event, run_loops

    _say_unconfigured(config)
    duration = float(config.plant["duration"])
    log_dir = Path(tempfile.mkdtemp(prefix="ros_logs.", dir=out))
    env = ros_environment(domain, str(log_dir))
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "ROS_LOG_DIR")})
    say = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    for line in _header(config, "run"):
        say(line)
    single = bool(getattr(args, "single_process", False))
    say(f"   ROS_DOMAIN_ID={domain}, discovery LOCALHOST"
        + (", private network namespace" if os.environ.get("AQM_PRIVATE_NETNS") == "1" else "")
        + (", the three nodes in this process" if single else "")
        + (f", {loops} loops /router1 .. /router{loops}" if loops > 1 else ""))
    namespaces = [f"/router{i + 1}" for i in range(loops)] if loops > 1 else [""]
    kw = dict(overrides=config.overrides, duration=duration, sample_period=config.plant["sample_period"],
              lockstep=config.plant["real_time_factor"] == 0, log=say, single_process=single,
              hold=config.tuner["retune.period"] if config.tuner["adapt"] else None)
    session = None
    try:
        if loops > 1:
            session = Session(env, out / "run.mcap", namespaces, single_process=single)
        stacks = [StackRun(config.path, out, env, namespace=ns, session=session,
                           events=[retune_event(at, values) for at, values in retunes], **kw)
                  for ns in namespaces]
        outcomes = run_loops(stacks) if loops > 1 else [stacks[0].run()]
    except RunFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        if session is not None:
            session.close()
        return 1
    except KeyboardInterrupt:
        if session is not None:
            session.close()
        print("interrupted: every node stopped, recording closed at " + str(out / "run.mcap"),
              file=sys.stderr)
        return 130
    if loops > 1:
        return _after_loops(args, config, outcomes, namespaces, out, retunes)
    return _after_run(args, config, outcomes[0], out, stacks[0].events, retunes)


def _after_run(args, config, outcome, out: Path, events, retunes) -> int:
    import numpy as np

    from .loop_figures import plot_loop
    from .trace import trace_from_mcap

    trace = trace_from_mcap(outcome.mcap)
    if len(trace) < 2:
        print(f"error: the recording {outcome.mcap} holds {len(trace)} queue samples", file=sys.stderr)
        return 1
    q_ref = _q_ref(trace, config, tuned=True)
    transient = _transient(args, config)
    metrics = _metrics(trace, q_ref, transient)
    designs = _designs(trace)
    design = designs[0]["design"] if designs else None
    extra = [_window(metrics, transient)]
    sample_period = config.plant["sample_period"]
    expected = int(round(config.plant["duration"] / sample_period))
    extra.append(("samples_recorded", len(trace),
                  f"recording: {len(trace)} queue samples (expected {expected}), "
                  f"{sum(outcome.counts.values())} messages on {len(outcome.counts)} topics, "
                  f"{outcome.wall_seconds:.1f} s wall"))
    extra += _event_rows(events, designs)
    lockstep = config.plant["real_time_factor"] == 0
    if lockstep and not args.no_compare:
        from .closed_loop import simulate

        ref = simulate(config, retunes=retunes)
        n = min(len(ref.trace), len(trace))
        diff = float(np.max(np.abs(ref.trace["q"][:n] - trace["q"][:n]))) if n else math.nan
        same_len = len(ref.trace) == len(trace)
        extra.append(("max_abs_dq_vs_simulate", diff,
                      f"ROS lockstep vs in-process `aqm simulate`: max |q_ROS - q_sim| = {fmt(diff)} packets "
                      f"over {n} samples" + ("" if same_len else
                                             f" (lengths differ: {len(trace)} vs {len(ref.trace)})")))
    extra += _paper_rows(config, design)
    # (a single-process run's nodes log into one file of ROS_LOG_DIR)
    outputs = {"recording": outcome.mcap,
               "logs": out / "logs" if (out / "logs").is_dir() else next(iter(outcome.logs.values()))}
    if not args.no_plot:
        for i, path in enumerate(plot_loop(trace, q_ref, out / "loop.png",
                                           title=f"aqm run: {config.path.name}", events=_marks(events))):
            outputs["plot" if i == 0 else "network"] = path
    ev_json = [_event_json(ev) for ev in events]
    with open(out / "summary.json", "w") as fh:
        fh.write(dumps({"design": design, "designs": designs, "q_ref": q_ref, "metrics": metrics,
                        "window": extra[0][1], "events": ev_json, "counts": outcome.counts}, indent=1))
    outputs["summary"] = out / "summary.json"
    _report(config, q_ref, designs, metrics, extra, outputs, args.json, ev_json)
    return 0


def _after_loops(args, config, outcomes, namespaces, out: Path, retunes) -> int:
    """The report of ``aqm run --loops K``: one row per loop (its recording complete, its
    trajectory against the in-process loop), the first loop's design; ``summary.json``."""
    import numpy as np

    from .loop_figures import plot_loop
    from .trace import trace_from_mcap

    mcap = outcomes[0].mcap
    sample_period = config.plant["sample_period"]
    expected = int(round(config.plant["duration"] / sample_period))
    lockstep = config.plant["real_time_factor"] == 0
    ref = None
    if lockstep and not args.no_compare:
        from .closed_loop import simulate

        ref = simulate(config, retunes=retunes).trace
    rows, docs, traces = [], [], {}
    for ns, outcome in zip(namespaces, outcomes):
        trace = traces[ns] = trace_from_mcap(mcap, namespace=ns)
        answers = outcome.counts.get(f"{ns}/mark_probability", 0)
        diff = math.nan
        if ref is not None and len(trace):
            n = min(len(ref), len(trace))
            diff = float(np.max(np.abs(ref["q"][:n] - trace["q"][:n])))
        q_ref = _q_ref(trace, config, tuned=True) if len(trace) >= 2 else math.nan
        metrics = _metrics(trace, q_ref) if len(trace) >= 2 else {}
        docs.append({"namespace": ns, "samples_recorded": len(trace), "answers_recorded": answers,
                     "expected": expected, "messages": sum(outcome.counts.values()),
                     "max_abs_dq_vs_simulate": diff, "q_ref": q_ref, "metrics": metrics,
                     "designs": _designs(trace) if len(trace) >= 2 else []})
        rows.append((ns, len(trace), answers, sum(outcome.counts.values()), fmt(diff),
                     fmt(metrics.get("settling_time")), fmt(metrics.get("q_p5")), fmt(metrics.get("q_p95"))))
    wall = max(o.wall_seconds for o in outcomes)
    outputs = {"recording": mcap,
               "logs": out / "logs" if (out / "logs").is_dir() else next(iter(outcomes[0].logs.values())),
               "summary": out / "summary.json"}
    first = traces[namespaces[0]]
    if not args.no_plot and len(first) >= 2:
        for i, path in enumerate(plot_loop(first, docs[0]["q_ref"], out / "loop.png",
                                           title=f"aqm run --loops {len(namespaces)}: {namespaces[0]}")):
            outputs["plot" if i == 0 else "network"] = path
    design = docs[0]["designs"][0]["design"] if docs[0]["designs"] else None
    summary = {"config": str(config.path), "design": design, "loops": docs, "wall_seconds": wall,
               "outputs": {k: str(v) for k, v in outputs.items()}}
    with open(out / "summary.json", "w") as fh:
        fh.write(dumps(summary, indent=1))
    complete = all(d["samples_recorded"] == expected and d["answers_recorded"] == expected for d in docs)
    summary["complete"] = complete
    if args.json:
        print(dumps(summary))
    else:
        if design is not None:
            from aqm_tuner.report import design_table

            print(f"\n== tuning of {namespaces[0]} (every loop runs the same config)")
            print(design_table(design))
        print(f"\n== {len(namespaces)} loops, {wall:.1f} s wall; samples expected per loop: {expected}"
              + ("" if ref is None else "; max |q_ROS - q_sim| against one in-process run"))
        print(table(rows, header=("loop", "samples", "answers", "messages", "max |dq| vs simulate",
                                  "settling [s]", "q p5", "q p95")))
        if not complete:
            print("   (a loop's recording holds fewer samples or answers than expected)")
        print("\n== outputs")
        for k, v in outputs.items():
            print(f"   {k:<10} {v}")
    return 0


def _paper_rows(config, design) -> list:
    """The paper-comparison rows (in-process runs of the paper's published PID points), if they apply."""
    from .closed_loop import paper_comparison

    if design is None or config.controller["law"] != "pid":
        return []
    if config.plant["model"] == "linux":   # in-process is real time too: two more whole runs
        return [(None, None, "the paper's published PID points are not run on the Linux plant (it runs "
                 "in real time: each would take the run's length again); aqm compare --plants linux "
                 "--laws paper_optimum,paper_remark runs them")]
    rows = paper_comparison(config, design)
    if not rows:
        return []
    return [("paper_comparison", rows, "the same plant in-process: the tuner's design against the "
             "paper's published PID points (Psi of the designed loop at each point)")]
