"""The packet profile against the comparison's controllers on a case's plant (issue 16).

    scripts/isolated .venv/bin/python bench/eval_packet_profile.py --case example \\
        --profile-network 40,250,0.3 --gain-factor 1.4 --noise-rms 0.89 --seeds 1,2,3

runs, for each controller, the closed loop of ``aqm compare``'s loop cell (the case's stack
config, the plant ``--model``, default packet) for every seed and prints the mean over the
seeds of the metrics after the transient (t >= ``--transient``): q mean/p5/p50/p95, the ISE
after the transient (the integral of (q - q0)^2 over t >= transient [packets^2 s], q0 the
case's whatever set point the controller holds; per seed on stderr), the share of
samples with p = 0, the mean p, utilisation (as the plant reports it), drops and timeouts
over the run.  The
controllers are ``aqm compare``'s entries (``--entries``: their design cells, as compare
builds them) and ``profile``: the ``packet`` profile's design (aqm_tuner.profiles) for
``--profile-network`` (default the case's tuner network) with the given calibration and noise
level, and the profile's anti-windup (``--anti-windup`` overrides it; ``--controller KEY=VALUE``
sets any other controller value of the profile, e.g. ``median_rate=1`` or ``q_ref=110``).
``--hold`` sets the robustness scenario's ``robust_resample_period`` [s], ``--plant KEY=VALUE``
(repeatable) any other plant value of the runs (e.g. ``robust_Tp_slew=0.1``, ``packet_rto=linux``,
``scenario=constant``).  Finished runs are cached in
``results/eval/cache`` (keyed by the run's values).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

CACHE = Path("results/eval/cache")


def case_values(case: str):
    from aqm_bringup.compare import CASES, _case_values
    return _case_values(CASES[case], None)


def entry_values(case: str, entry: str) -> dict:
    from aqm_bringup.compare import design_cell
    from aqm_bringup.compare_designs import design_options
    from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
    v = case_values(case)
    return design_cell({"entry": entry, "tuner": v[TUNER_NODE], "controller": v[CONTROLLER_NODE],
                        "plant": v[PLANT_NODE], "options": design_options(case, entry, {})})["values"]


def profile_values(args, tuner: dict):
    """The packet profile's design and the controller values the tuner would push."""
    from aqm_tuner.design import design
    from aqm_tuner.params import calibrated_values, controller_values, design_inputs
    from aqm_tuner.profiles import profile

    prof = profile("packet")
    values = {**tuner, **prof.tuner}
    cal = None
    if args.calibration:
        from aqm_tuner.calibration import load_calibration
        cal = load_calibration(args.calibration)
        values = dict(calibrated_values(values, calibration=cal))
    if args.profile_network:
        values.update(zip(("N", "C", "Tp"), args.profile_network))
    for key in ("gain_factor", "extra_delay", "noise_rms", "noise_weight"):
        if getattr(args, key) is not None:
            values[key] = getattr(args, key)
    values.update(args.tuner_values)
    result = design(**design_inputs(values)).to_dict()
    ctl = {"law": "pid", **controller_values(result, values), **prof.controller}
    if args.p_ff == "equilibrium":          # the equilibrium p the calibration measured, p0 / its gain factor
        ctl["p_ff"] = float(result["operating_point"]["p0"]) / (cal.equilibrium["gain_factor"].value if cal
                                                                 else values["gain_factor"])
    if args.anti_windup:
        ctl["anti_windup"] = args.anti_windup
    ctl.update(args.controller_values)
    return ctl, result


def metrics(trace, q0: float, transient: float) -> dict:
    t = np.asarray(trace["t"], float)
    q = np.asarray(trace["q"], float)
    p = np.asarray(trace["p"], float)
    after = t >= transient
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
    out = {"q_mean": float(np.mean(q[after])), "q_p5": float(np.percentile(q[after], 5)),
           "q_p50": float(np.percentile(q[after], 50)), "q_p95": float(np.percentile(q[after], 95)),
           "ise_after": float(np.sum((q[after] - q0) ** 2 * dt[after])),
           "p_zero": float(np.mean(p[after] <= 0.0)), "p_mean": float(np.mean(p[after])),
           "utilisation": float(np.mean(np.asarray(trace["utilisation"], float)[after]))}
    for k in ("drops", "timeouts"):
        if k in trace:
            x = np.asarray(trace[k], float)
            out[k] = float(x[-1] - x[0])
    return out


def run(case: str, ctl: dict, seed: int, model: str, hold, transient: float, extra=None) -> dict:
    from aqm_bringup.loop_cells import plant_loop
    from aqm_bringup.stack_config import load_stack_config
    from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
    from aqm_bringup.compare import CASES
    v = case_values(case)
    plant = {**v[PLANT_NODE], **CASES[case].plant, "model": model, "seed": int(seed)}
    if hold is not None and plant["scenario"] == "paper_robustness":
        plant["robust_resample_period"] = float(hold)
    plant.update(extra or {})
    controller = {**v[CONTROLLER_NODE], **ctl}
    key = hashlib.sha1(json.dumps([case, plant, controller, transient], sort_keys=True,
                                  default=str).encode()).hexdigest()[:16]
    f = CACHE / f"{key}.json"
    if f.exists():
        d = json.loads(f.read_text())
        if "q_mean" in d.get("metrics", d):
            return d.get("metrics", d)
    cfg = load_stack_config(None, {PLANT_NODE: plant, CONTROLLER_NODE: controller,
                                   TUNER_NODE: v[TUNER_NODE]})
    # the error against the case's q0 (a controller may hold another q_ref)
    m = metrics(plant_loop(cfg.plant, cfg.controller), float(v[CONTROLLER_NODE]["q_ref"]), transient)
    CACHE.mkdir(parents=True, exist_ok=True)
    f.write_text(json.dumps(m))
    return m


def triple(text: str):
    vals = [float(v) for v in text.split(",")]
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"{text!r} must be N,C,Tp")
    return tuple(vals)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--case", default="example", choices=("example", "robustness", "robustness_slow"))
    p.add_argument("--model", default="packet")
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--hold", type=float, default=None, help="robust_resample_period [s]")
    p.add_argument("--transient", type=float, default=20.0)
    p.add_argument("--entries", default="optimum,optimum_paper,robust,pie,pie_tuned,red")
    p.add_argument("--profile-network", type=triple, default=None, metavar="N,C,Tp")
    p.add_argument("--gain-factor", dest="gain_factor", type=float, default=None)
    p.add_argument("--extra-delay", dest="extra_delay", type=float, default=None)
    p.add_argument("--noise-rms", dest="noise_rms", type=float, default=None)
    p.add_argument("--noise-weight", dest="noise_weight", type=float, default=None)
    p.add_argument("--anti-windup", dest="anti_windup", default=None)
    p.add_argument("--plant", action="append", default=[], metavar="KEY=VALUE",
                   help="a plant value of the runs (repeatable)")
    p.add_argument("--no-profile", action="store_true", help="only the entries")
    p.add_argument("--calibration", default=None, metavar="FILE.json",
                   help="the profile from this calibration file (as compare's packet entry), then the flags")
    p.add_argument("--tuner", action="append", default=[], metavar="KEY=VALUE",
                   help="a tuner value of the profile's design (repeatable; e.g. w1_num=[0.02,2])")
    p.add_argument("--controller", action="append", default=[], metavar="KEY=VALUE",
                   help="a controller value of the profile (repeatable; e.g. tracking_tc=20)")
    p.add_argument("--p-ff", dest="p_ff", choices=("p0", "equilibrium"), default="p0",
                   help="the profile's feed-forward: the fluid p0 (as the tuner pushes it) or p0 / gain factor")
    args = p.parse_args(argv)
    from aqm_common.params import parse_value_text
    extra = {k: parse_value_text(v) for k, _, v in (a.partition("=") for a in args.plant)}
    args.controller_values = {k: parse_value_text(v) for k, _, v in
                              (a.partition("=") for a in args.controller)}
    args.tuner_values = {k: parse_value_text(v) for k, _, v in (a.partition("=") for a in args.tuner)}
    from aqm_common.interfaces import TUNER_NODE

    seeds = [int(s) for s in args.seeds.split(",")]
    controllers = {}
    if not args.no_profile:
        ctl, result = profile_values(args, case_values(args.case)[TUNER_NODE])
        fl = result["fluid"] or result
        print(f"profile: Kp = {ctl['kp']:.6g}, Ki = {ctl['ki']:.6g}, Kd = {ctl['kd']:.6g}, Tf = "
              f"{ctl['derivative_filter_tc']:.4g} s, anti_windup = {ctl['anti_windup']}; Psi "
              f"{result['psi']:.5g}, cost {result['cost']:.5g}, abscissa "
              f"{result['spectral_abscissa']:.4g} 1/s; fluid model: Psi {fl['psi']:.5g}, abscissa "
              f"{fl['spectral_abscissa']:.4g} 1/s", flush=True)
        controllers["profile"] = ctl
    for e in [e for e in args.entries.split(",") if e]:
        controllers[e] = entry_values(args.case, e)
    keys = ("q_mean", "q_p5", "q_p50", "q_p95", "ise_after", "p_zero", "p_mean", "utilisation",
            "drops", "timeouts")
    print(f"case {args.case}, model {args.model}, seeds {args.seeds}, hold {args.hold}, plant {extra}, "
          f"after t >= {args.transient:g} s (means over the seeds)")
    print("| controller | " + " | ".join(keys) + " | p95 - p5 |")
    print("|---|" + "---|" * (len(keys) + 1))
    for name, c in controllers.items():
        t0 = time.perf_counter()
        ms = [run(args.case, c, s, args.model, args.hold, args.transient, extra) for s in seeds]
        agg = {k: float(np.mean([m[k] for m in ms])) for k in keys if k in ms[0]}
        print(f"| {name} | " + " | ".join(f"{agg[k]:.4g}" if k in agg else "-" for k in keys)
              + f" | {agg['q_p95'] - agg['q_p5']:.4g} |", flush=True)
        print(f"  ({time.perf_counter() - t0:.0f} s; ISE after the transient per seed: "
              + ", ".join(f"{m['ise_after']:.4g}" for m in ms) + ")", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
