"""The design rules of ``aqm compare``'s controllers: a case's values -> the controller's values.

:data:`DESIGNS` maps each controller of :data:`aqm_bringup.compare_defs.ENTRIES` to its
rule ``values(ctx) -> (controller values, info)`` (``info``: a JSON-ready description:
gains, the rule in words, the linear analysis of its loop); :func:`design_cell` is the
sweep's design cell.  The rules for the baselines are :mod:`aqm_tuner.baseline_designs`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

from aqm_bringup.closed_loop import PAPER_NOMINAL, PAPER_OPTIMUM, PAPER_REMARK_POINT

from .compare_defs import CASES, ENTRIES, calibration_path, network_box, real_network

__all__ = ["DesignContext", "DESIGNS", "DECAY_SIGMA", "design_cell", "design_options", "linear_analysis",
           "boundary_gains"]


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


def _pid(ctx: DesignContext, kp: float, ki: float, kd: float) -> dict:
    """PID values as the tuner sets the controller up: q_ref = q0, p_ff = p0, its filter."""
    from aqm_tuner.linear_model import operating_point

    op = operating_point(*ctx.nominal)
    return {"law": "pid", "kp": float(kp), "ki": float(ki), "kd": float(kd), "q_ref": op.q0,
            "p_ff": op.p0, "derivative_filter_tc": float(ctx.tuner["derivative_filter_tc"])}


def linear_analysis(ctx: DesignContext, kp: float, ki: float, kd: float, tf: float | None = None) -> dict:
    """Psi and spectral abscissa [1/s] of gains (Kp, Ki, Kd) on the tuner's loop model.

    On the nominal network (the one the controller knows) and on the real one
    (the plant's, or the scenario's means); derived coefficients, the tuner's
    digital loop (its derivative filter, or ``tf`` [s]: the one the design chose).
    """
    from aqm_tuner.design import evaluate
    from aqm_tuner.linear_model import operating_point

    kw = ctx.loop_kwargs(coefficients="derived",
                         **({} if tf is None else {"derivative_filter_tc": float(tf)}))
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


def _adaptive(profile: str | None = None):
    """The start of the self-tuning loop: the design the tuner's values ask for
    (:func:`aqm_tuner.params.design_inputs`: with a calibration or a noise term when the case
    sets them; with ``profile`` that profile's tuner and controller values on top,
    :data:`aqm_tuner.profiles.PROFILES`), for the network the controller knows; the loop
    retunes it by itself with the same values (``info["tuner_values"]``: what the loop's tuner
    gets on top of the case's)."""
    def values(ctx: DesignContext):
        from aqm_tuner.design import design
        from aqm_tuner.params import design_inputs
        from aqm_tuner.profiles import PROFILES

        prof = PROFILES[profile] if profile else None
        tuner = {**ctx.tuner, **(prof.tuner if prof else {})}
        result = design(**design_inputs(tuner)).to_dict()
        what = f"the `{profile}` profile's design" if prof else "the tuner's design"
        out, info = _from_design(result, tuner, ctx,
                                 f"{what} for the network it knows, then self-tuning: it estimates N, C, "
                                 "Tp from the plant's telemetry and retunes for the estimate "
                                 "(docs/tuning.md section 17)")
        if prof:
            out = {**out, **prof.controller}
        return out, {**info, "adapt": True, "tuner_values": dict(prof.tuner) if prof else {}}
    return values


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


def _packet(ctx: DesignContext):
    """The ``packet`` profile (aqm_tuner.profiles) designed from the case's calibration file: the
    network the router measured, the gain factor, extra delay and noise measured, the filter
    chosen, the profile's anti-windup (``aqm design --profile packet --calibration FILE``)."""
    from aqm_tuner.calibration import calibration_from_dict
    from aqm_tuner.design import design
    from aqm_tuner.params import calibrated_values, controller_values, design_inputs
    from aqm_tuner.profiles import profile

    c = ctx.options["calibration"]
    cal = calibration_from_dict(c["document"], source=f"<config/calibration/{c['file']}>")
    prof = profile("packet")
    values = dict(calibrated_values({**ctx.tuner, **prof.tuner, "calibration_file": ""}, calibration=cal))
    result = design(**design_inputs(values)).to_dict()
    g = result["gains"]
    ctl = {"law": "pid", **controller_values(result, values), **prof.controller}
    tf = result["loop"]["derivative_filter_tc"]
    N, C, Tp = (values[k] for k in ("N", "C", "Tp"))
    rule = (f"the packet profile from config/calibration/{c['file']} ({cal.model} plant): designed for the "
            f"network the router measured, N = {N:.4g}, C = {C:.4g} packets/s, Tp = {Tp:.4g} s, gain factor "
            f"{values['gain_factor']:.3g}, extra delay {values['extra_delay'] * 1e3:.3g} ms, noise "
            f"{values['noise_rms']:.3g} packets rms; Tf chosen {tf:.3g} s, anti-windup {ctl['anti_windup']}")
    return ctl, {"gains": dict(g), "rule": rule, "design_psi": result["psi"], "design_cost": result.get("cost"),
                 "design_abscissa": result["spectral_abscissa"], "derivative_filter_tc": tf,
                 "calibration": {"file": c["file"], "network": [N, C, Tp], "told": list(cal.told),
                                 **{k: values[k] for k in ("gain_factor", "extra_delay", "noise_rms")}},
                 **linear_analysis(ctx, g["Kp"], g["Ki"], g["Kd"], tf=tf)}


def design_options(case: str, entry: str, options: Mapping[str, Any]) -> dict:
    """The ``options`` of a design cell's spec: the sweep's options for ``decay``; for ``packet`` the
    case's calibration file, its content included (a new calibration is a new cell)."""
    import json

    if entry == "decay":
        return dict(options)
    if entry == "packet":
        name = CASES[case].calibration
        path = calibration_path(name) if name else None
        if path is None:
            raise ValueError(f"case {case!r} has no calibration file for the packet profile "
                             f"({name or 'none named'}; `aqm calibrate` writes one)")
        return {"calibration": {"file": name, "document": json.loads(path.read_text())}}
    return {}


#: entry name -> its design rule
DESIGNS: dict[str, Callable[[DesignContext], tuple[dict, dict]]] = {
    "paper_optimum": _fixed(PAPER_OPTIMUM, "the paper's published optimum"),
    "paper_remark": _fixed(PAPER_REMARK_POINT, "the paper's remark point"),
    "paper_boundary": _paper_boundary(False),
    "paper_optimum_known": _paper_point_known,
    "paper_boundary_known": _paper_boundary(True),
    "optimum": _optimum("derived"),
    "optimum_paper": _optimum("paper"),
    "decay": _decay,
    "robust": _robust,
    "adaptive": _adaptive(),
    "adaptive_packet": _adaptive("packet"),
    "pi_hollot": _hollot(False),
    "pi_hollot_pm": _hollot(True),
    "pie": _pie(False),
    "pie_tuned": _pie(True),
    "red": _red,
    "packet": _packet,
}
if set(DESIGNS) != set(ENTRIES):          # the catalogue and the rules name the same controllers
    raise ImportError(f"compare_designs.DESIGNS {sorted(DESIGNS)} and compare_defs.ENTRIES "
                      f"{sorted(ENTRIES)} differ")


def design_cell(spec: Mapping[str, Any]) -> dict:
    """The design cell: ``{"entry", "tuner", "controller", "plant", "options"}`` -> values and info."""
    ctx = DesignContext(dict(spec["tuner"]), dict(spec["controller"]), dict(spec["plant"]),
                        dict(spec.get("options", {})))
    values, info = DESIGNS[spec["entry"]](ctx)
    return {"values": values, "info": info}
