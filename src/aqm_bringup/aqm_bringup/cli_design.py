"""``aqm design | region | evaluate | plot``: the tuner core on the command line.

Every verb takes the network (``--N --C --Tp --q0``), the coefficient
convention, the loop (``--sample-period --latency --derivative-filter-tc``),
the plant's calibration (``--gain-factor --extra-delay``) and the weights
(``--w1-num/--w1-den/--w2-num/--w2-den``, descending powers of s); ``design``
and ``evaluate`` the noise the cost prices (``--noise-rms --noise-weight``),
``design`` the range it chooses the derivative filter in
(``--derivative-filter-range LOW:HIGH``) and a named design (``--profile``:
:mod:`aqm_tuner.profiles`); ``design`` and ``evaluate`` a calibration file
(``--calibration FILE``, written by ``aqm calibrate``: the network the router
measured, the gain factor, the extra delay and the noise measured; with
``--calibration-network told`` the network the tuner was told instead, the gain
and the delay described against it).  The values are resolved in layers: the
defaults, then the profile's, then the calibration's, then the flags given.
``--json`` prints one JSON object on stdout instead of the table.  A bad value is refused with its
name, the value and the allowed range (exit status 2); a network no PID can
stabilise exits with status 1 and the reason.

Only numpy is imported for ``design``, ``region`` and ``evaluate`` (matplotlib
only when a plot is written), so ``aqm design`` answers in well under a second.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import replace

from aqm_common.params import ParameterError, ParamSpec, validate

from aqm_tuner.network_params import NETWORK_CHOICES
from aqm_tuner.params import OWN_PARAMS
from aqm_tuner.profiles import PROFILES, profile as named_profile
from aqm_common.text import fmt, key_value_table
from aqm_tuner.report import design_rows

# the tuner node's parameter table is the one definition of these values and ranges; the
# CLI's loop defaults are 0, the paper's continuous PID (the node designs for its digital loop)
_TUNER = {s.name: s for s in OWN_PARAMS}     # the self-tuning ones are not the design's
NETWORK = tuple(_TUNER[n] for n in ("N", "C", "Tp", "q0"))
LOOP = tuple(replace(_TUNER[n], default=0.0) for n in ("sample_period", "latency", "derivative_filter_tc"))
#: the plant description's calibration (every verb) and the cost's noise term (design, evaluate)
CALIBRATION = tuple(_TUNER[n] for n in ("gain_factor", "extra_delay"))
NOISE = tuple(_TUNER[n] for n in ("noise_rms", "noise_weight"))
#: the values a verb resolves (defaults, then a profile's, then the flags given)
_RESOLVED = tuple(s.name for s in LOOP + CALIBRATION + NOISE) + (
    "derivative_filter_min", "derivative_filter_max")
POINT = (
    ParamSpec("r0", 1.0, "normalised integral gain K Ki (> 0 for stability)"),
    ParamSpec("r1", 1.0, "normalised proportional gain K Kp"),
    ParamSpec("r2", 1.0, "normalised derivative gain K Kd + R0"),
)
PLOT_KINDS = ("g", "psi", "region", "all")


def _typed(spec: ParamSpec):
    def parse(text: str):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{spec.name} = {text!r} is not a number: must be {spec.range_text()}") from None
        try:
            return validate(spec, value)
        except ParameterError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    parse.__name__ = spec.name
    return parse


def _network_value(spec: ParamSpec):
    """A value, or (for the design verb) a range 'low:high' -> robust design over the box."""
    one = _typed(spec)

    def parse(text: str):
        if ":" in text:
            a, _, b = text.partition(":")
            lo, hi = one(a), one(b)
            if not lo < hi:
                raise argparse.ArgumentTypeError(
                    f"{spec.name} = {text!r}: a range must be low:high with low < high")
            return (lo, hi)
        return one(text)
    parse.__name__ = spec.name
    return parse


def _decay_network(text: str) -> tuple[float, float, float]:
    """``N,C,Tp``: a further network on which the decay rate must hold, each value
    validated by the tuner's parameter spec of that name."""
    parts = [v for v in text.replace(",", " ").split()]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(
            f"decay-network = {text!r} must be three numbers N,C,Tp (flows, packets/s, s)")
    return tuple(_typed(_TUNER[name])(v) for name, v in zip(("N", "C", "Tp"), parts))


def _filter_range(text: str) -> tuple[float, float]:
    """``LOW:HIGH`` [s]: the range in which the design chooses the derivative filter."""
    lo_spec, hi_spec = _TUNER["derivative_filter_min"], _TUNER["derivative_filter_max"]
    a, sep, b = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(
            f"derivative-filter-range = {text!r} must be LOW:HIGH [s] with 0 < LOW < HIGH <= "
            f"{hi_spec.max:g}")
    lo, hi = _typed(lo_spec)(a), _typed(hi_spec)(b)
    if not 0 < lo < hi:
        raise argparse.ArgumentTypeError(
            f"derivative-filter-range = {text!r} is out of range: must be LOW:HIGH with "
            f"0 < LOW < HIGH <= {hi_spec.max:g} s")
    return lo, hi


def _coeffs(spec: ParamSpec):
    """Comma-separated coefficients, validated by the tuner's parameter spec (range, length)."""
    name = spec.name.replace("_", "-")

    def parse(text: str):
        try:
            vals = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name} = {text!r} must be numbers separated by commas "
                "(coefficients in descending powers of s)") from None
        if not vals or not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"{name} = {text!r} must be finite numbers")
        try:
            return validate(spec, tuple(vals))
        except ParameterError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    parse.__name__ = spec.name
    return parse


def _add_common(p: argparse.ArgumentParser, verb: str) -> None:
    g = p.add_argument_group("network (the linearisation point)")
    for spec in NETWORK:
        # default None: resolve_values fills in the calibration's network, else the default
        if verb == "design":
            g.add_argument(f"--{spec.name}", type=_network_value(spec), default=None,
                           help=f"{spec.describe()} (default {spec.default:g}, or the calibration's); "
                                f"LOW:HIGH designs one PID for every vertex of the box")
        else:
            g.add_argument(f"--{spec.name}", type=_typed(spec), default=None,
                           help=f"{spec.describe()} (default {spec.default:g}"
                                + (", or the calibration's)" if verb == "evaluate" else ")"))
    p.add_argument("--coefficients", choices=("derived", "paper"), default="derived",
                   help="s^2 coefficient of D(s): 'derived' W0 R0^2 (the linearisation, default) "
                        "or 'paper' W0 R0 (the paper's numerical example)")
    g = loop_group = p.add_argument_group("loop (digital PID as implemented by aqm_pid_controller)")
    for spec in LOOP:
        g.add_argument("--" + spec.name.replace("_", "-"), dest=spec.name, type=_typed(spec),
                       default=None, help=f"{spec.describe()} (default {spec.default:g})")
    g = p.add_argument_group("calibration of the plant (default: the fluid model)")
    for spec, metavar in zip(CALIBRATION, ("K", "S")):
        g.add_argument("--" + spec.name.replace("_", "-"), dest=spec.name, type=_typed(spec),
                       default=None, metavar=metavar,
                       help=f"{spec.describe()} (default {spec.default:g})")
    if verb in ("design", "evaluate"):
        g.add_argument("--calibration", metavar="FILE.json", default=None,
                       help="a calibration file of `aqm calibrate`: the design is made for the network "
                            "the router measured, with the gain factor, extra delay and noise measured "
                            "(docs/tuning.md, section 16.7); flags given win")
        g.add_argument("--calibration-network", choices=NETWORK_CHOICES, default="measured",
                       help="with --calibration: design for the network the router measured (default) or "
                            "the one the tuner was told (the gain and delay described against it)")
        g = p.add_argument_group("noise the cost prices (default: none, the paper's cost)")
        for spec, metavar in zip(NOISE, ("Q", "W")):
            g.add_argument("--" + spec.name.replace("_", "-"), dest=spec.name, type=_typed(spec),
                           default=None, metavar=metavar,
                           help=f"{spec.describe()} (default {spec.default:g})")
    if verb == "design":
        loop_group.add_argument("--derivative-filter-range", dest="derivative_filter_range",
                       type=_filter_range, default=None, metavar="LOW:HIGH",
                       help="choose the derivative filter time constant Tf [s] in [LOW, HIGH] "
                            "(minimising the cost; the certificate is for the Tf chosen); "
                            "default: the fixed --derivative-filter-tc")
        p.add_argument("--profile", choices=tuple(PROFILES), default=None,
                       help="a named design: " + "; ".join(
                           f"'{n}': {pr.summary}" for n, pr in PROFILES.items())
                           + " (aqm_tuner.profiles; the flags given win over it)")
    g = p.add_argument_group("weights W(s) = num(s)/den(s), comma-separated, descending powers")
    helps = {"w1_num": "W1 numerator (default 0.01,1: 1 + 0.01 s)",
             "w1_den": "W1 denominator (default 1,0.01: s + 0.01)",
             "w2_num": "W2 numerator (default 1,1: s + 1)",
             "w2_den": "W2 denominator (default 1)"}
    for name, text in helps.items():
        spec = _TUNER[name]
        g.add_argument("--" + name.replace("_", "-"), dest=name, type=_coeffs(spec),
                       default=spec.default, help=f"{text}; {spec.range_text()}")
    if verb in ("design", "region", "evaluate"):
        spec = _TUNER["decay"]
        p.add_argument("--decay", type=_typed(spec), default=0.0, metavar="SIGMA",
                       help={"design": "minimise Psi over the gains placing every characteristic "
                                       "root left of Re s = -SIGMA [1/s] (default 0: all "
                                       "stabilising gains); below the network's max_decay",
                             "region": "also the set placing every root left of Re s = -SIGMA "
                                       "[1/s], beside the stable region",
                             "evaluate": "also certify the decay rate SIGMA [1/s]"}[verb])
    if verb == "design":
        p.add_argument("--decay-network", dest="decay_networks", type=_decay_network, action="append",
                       default=[], metavar="N,C,Tp",
                       help="a further network (flows, packets/s, s) on which the same gains must "
                            "place every root left of Re s = -SIGMA too, certified on each "
                            "(repeatable; needs --decay > 0), e.g. the real plant 40,250,0.3")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def add_arguments(parser: argparse.ArgumentParser, verb: str) -> None:
    """Fill the sub-parser of ``verb``."""
    _add_common(parser, verb)
    if verb == "region":
        parser.add_argument("--r1", type=_typed(POINT[1]), default=None,
                            help="the slice r1 = K Kp (default: the optimum's r1)")
        parser.add_argument("--plot", metavar="FILE.png", default=None,
                            help="write the region figure (optimum, centre, a boundary point)")
        parser.add_argument("--mark", nargs=2, type=float, metavar=("R2", "R0"), default=None,
                            help="also mark this point in the figure (e.g. a published optimum)")
    elif verb == "evaluate":
        for spec in POINT:
            parser.add_argument(f"--{spec.name}", type=_typed(spec), required=True,
                                help=spec.describe())
    elif verb == "plot":
        parser.add_argument("--what", choices=PLOT_KINDS, default="all",
                            help="g: g(w) and its zoom; psi: min Psi versus r1; region: the "
                                 "optimum's slice; all (default)")
        parser.add_argument("--out", metavar="DIR", default=".",
                            help="directory for the PNG files (default: current directory)")
        parser.add_argument("--points", type=int, default=41,
                            help="r1 values for the Psi-versus-r1 curve (default 41)")
        parser.add_argument("--prefix", default="",
                            help="prefix of the file names (default none)")


def resolve_values(args) -> dict:
    """The network, loop, calibration, noise and filter-range values of a verb (tuner parameter
    names), in layers: the CLI's defaults (the paper's network, the continuous PID on the
    fluid plant, the paper's cost), then the profile's (``--profile``), then the calibration
    file's (``--calibration``: the network it measured, or the told one with
    ``--calibration-network told``; its sample period; its gain factor, extra delay and noise,
    described against the network designed for), then the flags given.  The result is also set
    on ``args`` (so ``args.N``, ``args.sample_period`` ... are the values in force)."""
    net_names = tuple(s.name for s in NETWORK)
    vals = {s.name: s.default for s in NETWORK + LOOP + CALIBRATION + NOISE}
    vals.update(derivative_filter_min=0.0, derivative_filter_max=0.0)
    name = getattr(args, "profile", None)
    if name:
        vals.update({k: v for k, v in named_profile(name).tuner.items() if k in _RESOLVED})
    cal = _calibration(args)
    if cal is not None:
        vals.update(zip(net_names, cal.design_network(args.calibration_network)))
        vals["sample_period"] = cal.sample_period
    for k in net_names:
        given = getattr(args, k, None)
        if given is not None:
            vals[k] = given
    if cal is not None:
        if any(isinstance(vals[k], tuple) for k in net_names):
            raise ValueError("--calibration with a box of networks is not supported: the calibration "
                             "describes one plant; give one network")
        vals.update(cal.design_values(tuple(vals[k] for k in net_names)))
    for k in vals:
        given = getattr(args, k, None)
        if given is not None and k not in net_names:
            vals[k] = given
    rng = getattr(args, "derivative_filter_range", None)
    if rng is not None:
        vals["derivative_filter_min"], vals["derivative_filter_max"] = rng
    for k, v in vals.items():
        setattr(args, k, v)
    return vals


def _calibration(args):
    """The calibration file of ``--calibration`` (checked; ValueError naming a bad field), or None."""
    path = getattr(args, "calibration", None)
    if path is None:
        return None
    from aqm_tuner.calibration import load_calibration

    cal = load_calibration(path)
    args.calibration_loaded = cal
    return cal


def _plant(args):
    """The plant description of the resolved values (ValueError naming a bad one)."""
    from aqm_tuner.design import design_model

    return design_model(*_net(args), coefficients=args.coefficients,
                        sample_period=args.sample_period, latency=args.latency,
                        derivative_filter_tc=args.derivative_filter_tc,
                        gain_factor=args.gain_factor, extra_delay=args.extra_delay)


def _weights(args) -> dict:
    return dict(w1=(args.w1_num, args.w1_den), w2=(args.w2_num, args.w2_den))


def _noise(args) -> dict:
    return dict(noise_rms=getattr(args, "noise_rms", 0.0) or 0.0,
                noise_weight=getattr(args, "noise_weight", _TUNER["noise_weight"].default))


def _kwargs(args) -> dict:
    return dict(coefficients=args.coefficients, **_weights(args), sample_period=args.sample_period,
                latency=args.latency, derivative_filter_tc=args.derivative_filter_tc)


def _decay(args) -> float:
    return getattr(args, "decay", 0.0)


def _net(args):
    return (args.N, args.C, args.Tp, args.q0)


def _header(args) -> str:
    loop = ("continuous PID" if args.sample_period == 0 else f"digital PID, T = {args.sample_period:g} s")
    extra = []
    if args.latency:
        extra.append(f"latency {args.latency:g} s")
    if getattr(args, "derivative_filter_max", 0.0):
        extra.append(f"derivative filter chosen in [{args.derivative_filter_min:g}, "
                     f"{args.derivative_filter_max:g}] s")
    elif args.derivative_filter_tc:
        extra.append(f"derivative filter {args.derivative_filter_tc:g} s")
    if extra:
        loop += " (" + ", ".join(extra) + ")"
    plant = "fluid plant"
    if args.gain_factor != 1.0 or args.extra_delay != 0.0:
        plant = (f"calibrated plant (gain factor {args.gain_factor:.4g}, extra delay "
                 f"{args.extra_delay:.4g} s)")
    cal = getattr(args, "calibration_loaded", None)
    if cal is not None:
        plant += (f" from {args.calibration} ({cal.model} plant; the network "
                  + ("the router measured" if args.calibration_network == "measured" else "the tuner was told")
                  + ")")
    cost = ""
    if getattr(args, "noise_rms", 0.0):
        cost = (f"; cost Psi + noise term (noise {args.noise_rms:g} packets rms, weight "
                f"{args.noise_weight:g})")
    name = getattr(args, "profile", None)
    return ((f"profile {name}: " if name else "")
            + f"N = {args.N:.6g} flows, C = {args.C:.6g} packets/s, Tp = {args.Tp:.6g} s, "
            f"q0 = {args.q0:g} packets; {args.coefficients} coefficients; {plant}; {loop}{cost}")


def _print(args, obj: dict, rows: list, title: str) -> None:
    if args.json:
        print(json.dumps(obj, allow_nan=False))
    else:
        print(f"aqm {args.verb}: {title}")
        print(_header(args))
        print(key_value_table(rows))


def _run_design(args) -> int:
    from aqm_tuner.design import design

    vals = resolve_values(args)
    if any(isinstance(v, tuple) for v in _net(args)):
        if _decay(args) > 0:
            raise ValueError(f"--decay {_decay(args):g} with a box of networks is not supported: "
                             "give one network (or --decay 0)")
        beyond = [k for k in ("gain_factor", "extra_delay", "noise_rms", "derivative_filter_max")
                  if vals[k] != _TUNER[k].default] + (["profile"] if args.profile else [])
        beyond += ["calibration"] if getattr(args, "calibration", None) else []
        if beyond:
            raise ValueError("a box of networks (the robust design) is on the fluid plant with a "
                             "fixed filter and the paper's cost: " + ", ".join(
                                 "--" + k.replace("_", "-") for k in beyond)
                             + " is not supported there; give one network")
        return _run_robust(args)
    if args.decay_networks and not _decay(args) > 0:
        raise ValueError("--decay-network needs --decay SIGMA > 0 (the decay rate that must hold "
                         "on those networks as well)")
    rng = None if vals["derivative_filter_max"] == 0 else (vals["derivative_filter_min"],
                                                           vals["derivative_filter_max"])
    res = design(plant=_plant(args), **_weights(args), **_noise(args), decay=_decay(args),
                 derivative_filter_range=rng,
                 decay_networks=[tuple(n) for n in args.decay_networks] or None)
    d = res.to_dict()
    if args.profile:
        d["profile"] = named_profile(args.profile).to_dict()
    _add_calibration_file(args, d)
    rows = design_rows(d) + [("time", f"{d['seconds']:.3f} s")]
    if args.profile and d["profile"]["controller"]:
        rows.append(("controller", ", ".join(f"{k} = {v}" for k, v in
                                             d["profile"]["controller"].items())
                     + f" (the {args.profile} profile's; set it on the controller)"))
    title = ("certified optimum of the mixed sensitivity" if not _noise(args)["noise_rms"]
             else "certified optimum of the mixed sensitivity plus the noise term")
    _print(args, d, rows, title)
    return 0


def _add_calibration_file(args, d: dict) -> None:
    """The calibration file a design or evaluation used, in its JSON (``calibration_file``)."""
    cal = getattr(args, "calibration_loaded", None)
    if cal is None:
        return
    d["calibration_file"] = {
        "path": str(args.calibration), "model": cal.model, "network": args.calibration_network,
        "measured": list(cal.network), "told": list(cal.told),
        "values": {k: getattr(args, k) for k in ("gain_factor", "extra_delay", "noise_rms")}}


def _run_robust(args) -> int:
    from aqm_tuner.robust import networks_from_box, robust_design

    nets = networks_from_box(*_net(args))
    res = robust_design(nets, **_kwargs(args))
    d = res.to_dict()
    g = d["gains"]
    rows = [("networks", f"{len(nets)} (vertices of the box)"),
            ("Kp range", f"[{d['kp_range'][0]:.6e}, {d['kp_range'][1]:.6e}]"),
            ("gains", f"Kp = {g['Kp']:.6e}   Ki = {g['Ki']:.6e}   Kd = {g['Kd']:.6e}"),
            ("worst Psi", f"{d['worst_psi']:.8g} (network {d['worst_network']})")]
    for i, p in enumerate(d["plants"]):
        n, m = p["network"], p["margins"]
        rows.append((f"#{i} N={n['N']:g} C={n['C']:g} Tp={n['Tp']:g} q0={n['q0']:g}",
                     f"Psi {p['psi']:.5g}   abscissa {p['spectral_abscissa']:.4g}   "
                     f"GM {fmt(m['gain_margin'], '.3g')}   PM {fmt(m['phase_margin'], '.3g')} deg   "
                     f"DM {fmt(m['delay_margin'], '.3g')} s   "
                     + ("stable" if p["stable"] else "NOT STABLE")))
    rows.append(("time", f"{d['seconds']:.3f} s"))
    if args.json:
        print(json.dumps(d, allow_nan=False))
    else:
        print("aqm design: one PID for a box of networks (worst-case Psi)")
        print(f"{args.coefficients} coefficients")
        print(key_value_table(rows))
    return 0


def _run_evaluate(args) -> int:
    from aqm_tuner.design import evaluate

    resolve_values(args)
    d = evaluate(args.r0, args.r1, args.r2, plant=_plant(args), **_weights(args), **_noise(args),
                 decay=_decay(args)).to_dict()
    _add_calibration_file(args, d)
    m = d["margins"]
    rows = [
        ("point", f"r0 = {args.r0:g}   r1 = {args.r1:g}   r2 = {args.r2:g}"),
        ("gains", f"Kp = {d['gains']['Kp']:.6e}   Ki = {d['gains']['Ki']:.6e}   "
                  f"Kd = {d['gains']['Kd']:.6e}"),
        ("Psi", f"{d['psi']:.8g}  (peak at w = {fmt(d['psi_peak_omega'], '.5g')} rad/s)"),
        ("stable", f"{d['stable']}  (spectral abscissa {d['spectral_abscissa']:.6g} 1/s, "
                   f"Nyquist count {d['unstable_roots']})"),
        ("margins", f"gain {fmt(m['gain_margin'], '.4g')}   phase {fmt(m['phase_margin'], '.4g')} deg"
                    f"   delay {fmt(m['delay_margin'], '.4g')} s"),
    ]
    if _decay(args) > 0:
        rows.append(("decay", f"{'met' if d['decay_met'] else 'NOT met'}: {d['decay_roots']} roots "
                              f"right of Re s = -{_decay(args):g}"))
    _print(args, d, rows, "one point")
    return 0


def _slice_marks(model, sl, r1, wts):
    """(optimum, centre, boundary point) of a slice's first cell, as [r2, r0]."""
    import numpy as np

    from aqm_tuner.cost import PsiEvaluator
    from aqm_tuner.design import slice_optimum
    from aqm_tuner.geometry import polygon_centroid

    cell = sl.cells[0]
    c = polygon_centroid(cell)
    edges = np.roll(cell, -1, axis=0) - cell
    k = int(np.argmax(np.hypot(edges[:, 0], edges[:, 1])))
    b = cell[k] + 0.5 * edges[k]                  # middle of the longest edge
    R0 = model.op.R0
    ev = PsiEvaluator(model, wts, gain_box=(1.5 * float(cell[:, 1].max()) + 1, abs(r1) + 1,
                                            1.5 * float(max(abs(cell[:, 0] - R0))) + 1))
    x, p = slice_optimum(model, r1, ev, [cell] if model.ideal else None)
    opt = None if x is None else [float(x[2]), float(x[0])]
    return opt, p, [float(c[0]), float(c[1])], [float(b[0]), float(b[1])]


def _writable_file(path: str, flag: str) -> None:
    """Refuse (ValueError, exit 2) an output file whose directory does not exist or is not writable."""
    folder = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(folder):
        raise ValueError(f"{flag} {path}: cannot write: the directory {folder} does not exist")
    if not os.access(folder, os.W_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        raise ValueError(f"{flag} {path}: cannot write: permission denied")
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path}: is a directory, must be a file name (FILE.png)")


def _writable_dir(path: str, flag: str) -> None:
    """Create the output directory or refuse (ValueError, exit 2) with the reason."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot create the directory: {exc.strerror}") from None
    if not os.access(path, os.W_OK):
        raise ValueError(f"{flag} {path}: cannot write: permission denied")


def _run_region(args) -> int:
    from aqm_tuner.cost import weights
    from aqm_common.jsonutil import to_jsonable
    from aqm_tuner.design import check_point, design
    from aqm_tuner.stability import r1_range, region

    if args.plot:
        _writable_file(args.plot, "--plot")
    resolve_values(args)
    kw = _weights(args)
    model = _plant(args)
    wts = weights(kw["w1"], kw["w2"])
    r1 = args.r1
    if r1 is None:
        r1 = design(plant=model, **kw).r.r1
    check_point(model, 1.0, r1, model.op.R0)
    sl = region(model, r1)
    d = sl.to_dict()
    why = sl.reason
    if not sl.cells:
        rr = r1_range(model)
        if rr.found and not any(a < r1 < b for a, b in rr.intervals):
            why = (f"r1 = {r1:g} is outside the stabilising r1 range "
                   + ", ".join(f"({a:.6g}, {b:.6g})" for a, b in rr.intervals))
            d["reason"] = why
    rows = [("r1", f"{r1:g}"), ("kind", sl.kind),
            ("stable cells", str(len(sl.cells)) + ("" if sl.cells else f"  ({why})"))]
    if sl.cells:
        opt, p, centre, bnd = _slice_marks(model, sl, r1, wts)
        d["optimum"] = {"r2": opt[0], "r0": opt[1], "psi": p} if opt else None
        d["centre"] = {"r2": centre[0], "r0": centre[1]}
        d["boundary_point"] = {"r2": bnd[0], "r0": bnd[1]}
        cell = sl.cells[0]
        verts = "  ".join(f"({x:.4g}, {y:.4g})" for x, y in cell) if len(cell) <= 8 \
            else f"{len(cell)} vertices, r2 in [{cell[:, 0].min():.4g}, {cell[:, 0].max():.4g}], " \
                 f"r0 in [{cell[:, 1].min():.4g}, {cell[:, 1].max():.4g}]"
        rows += [("cell [r2, r0]", verts)]
        if opt:
            rows += [("slice optimum", f"r2 = {opt[0]:.6f}   r0 = {opt[1]:.6f}   Psi = {p:.6g}")]
        rows += [("centre", f"r2 = {centre[0]:.6f}   r0 = {centre[1]:.6f}")]
    freqs = d["crossing_frequencies"]
    rows += [("crossing freqs", ", ".join(fmt(w, ".5g") if not isinstance(w, list)
                                          else f"[{w[0]:.5g}, {w[1]:.5g}]" for w in freqs)
              + " rad/s"),
             ("truncation", f"no boundary beyond w = {sl.omega_max:.5g} rad/s meets the cell")]
    dsl = None
    if _decay(args) > 0:
        from aqm_tuner.decay import decay_slice

        dsl = decay_slice(model, r1, _decay(args))
        d["decay"] = {"sigma": _decay(args), "cells": dsl.to_dict()["cells"],
                      "real_root_line": list(dsl.lines[0][1:]) if dsl.lines else None,
                      "omega_max": dsl.omega_max, "reason": dsl.reason or None}
        rows.append((f"decay {_decay(args):g} 1/s",
                     f"{len(dsl.cells)} cells with every root left of Re s = -{_decay(args):g}"
                     + (f"  ({dsl.reason})" if dsl.reason else "")))
    if args.plot and sl.cells:
        from .tuning_figures import plot_region
        plot_region(model, sl, args.plot, optimum=opt, centre=centre, boundary=bnd,
                    mark=args.mark, decay=dsl)
        rows.append(("plot", args.plot))
        d["plot"] = args.plot
    _print(args, to_jsonable(d), rows, "stable set in the (r2, r0) plane")
    return 0


def _run_plot(args) -> int:
    import numpy as np

    from . import tuning_figures as plots
    from aqm_tuner.cost import weights
    from aqm_tuner.design import design, min_psi_curve
    from aqm_tuner.stability import region

    if not 2 <= args.points <= 400:
        raise ValueError(f"--points {args.points} is out of range: must be in [2, 400]")
    _writable_dir(args.out, "--out")

    def name(base: str) -> str:
        return os.path.join(args.out, args.prefix + base)

    resolve_values(args)
    kw = _weights(args)
    model = _plant(args)
    wts = weights(kw["w1"], kw["w2"])
    res = design(plant=model, **kw)
    written = []
    if args.what in ("g", "all"):
        written += plots.plot_g(model, res.r1_range, name("g_omega.png"), name("g_omega_zoom.png"))
    if args.what in ("psi", "all"):
        lo, hi = res.r1_range
        r1s = lo + (hi - lo) * (np.arange(args.points) + 0.5) / args.points
        r1s, psis, _ = min_psi_curve(model, r1s, wts)
        written.append(plots.plot_psi_vs_r1(r1s, psis, res.r.r1, res.psi, name("psi_vs_r1.png")))
    if args.what in ("region", "all"):
        sl = region(model, res.r.r1)
        if sl.cells:
            opt, p, centre, bnd = _slice_marks(model, sl, res.r.r1, wts)
            path = name("region.png")
            written.append(plots.plot_region(model, sl, path, optimum=opt, centre=centre,
                                             boundary=bnd))
    out = {"files": written, "r": res.r.to_dict(), "psi": res.psi, "r1_range": list(res.r1_range)}
    _print(args, out, [("wrote", p) for p in written], "figures")
    return 0


def run(args) -> int:
    """Run ``args.verb``; returns the exit status."""
    from aqm_tuner.design import NotStabilisable

    handlers = {"design": _run_design, "region": _run_region, "evaluate": _run_evaluate,
                "plot": _run_plot}
    try:
        return handlers[args.verb](args)
    except NotStabilisable as exc:
        print(f"aqm {args.verb}: not stabilisable: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"aqm {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:          # e.g. a figure that cannot be written after all
        print(f"aqm {args.verb}: error: {exc}", file=sys.stderr)
        return 2
