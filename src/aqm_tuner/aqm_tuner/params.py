"""Parameters of the ``aqm_tuner`` node (pure: no rclpy).

The nominal network the design is made for, the cost weights, the coefficient
convention, the digital loop it designs for, the calibration of the plant
(``gain_factor``, ``extra_delay``), the noise the cost prices (``noise_rms``,
``noise_weight``), the range in which the design chooses the derivative filter, and
how it talks to the controller.  A calibration file (``calibration_file``, written by
``aqm calibrate``) replaces ``gain_factor``, ``extra_delay`` and ``noise_rms`` with the
values it measured and, with ``calibration_network`` = ``measured`` (the default), N, C,
Tp with the network the router measured (:func:`calibrated_values`).
:func:`plant_description` and :func:`design_inputs` turn the values into the plant
description and the arguments of :func:`aqm_tuner.design.design`.
"""

from __future__ import annotations

from typing import Any, Mapping

from aqm_common.params import ParamSpec
from aqm_pid_controller.params import SPECS as _CONTROLLER_SPECS

from .cost import DEFAULT_W1, DEFAULT_W2
from .linear_model import DOMAIN
from .network_params import NETWORK_PARAMS
from .noise import NOISE_RMS_MAX, NOISE_WEIGHT, NOISE_WEIGHT_MAX

#: the controller's default derivative filter: the tuner designs for what the controller runs
_TF_DEFAULT = next(s.default for s in _CONTROLLER_SPECS if s.name == "derivative_filter_tc")

#: parameters whose change means a new design (a SetParameters call on any of
#: them retunes; a refused design refuses the whole set)
DESIGN_KEYS = ("N", "C", "Tp", "q0", "coefficients", "w1_num", "w1_den", "w2_num", "w2_den",
               "sample_period", "latency", "derivative_filter_tc", "decay", "gain_factor",
               "extra_delay", "noise_rms", "noise_weight", "derivative_filter_min",
               "derivative_filter_max", "calibration_file", "calibration_network")

_D = DOMAIN
_CMAX = _D.weight_coefficient_max
_WEIGHT_NOTE = (f"descending powers of s; coefficients in [-{_CMAX:g}, {_CMAX:g}], corner "
                f"frequencies in [{_D.corner_min:g}, {_D.corner_max:g}] rad/s (the design domain)")

#: the tuner's parameters without the self-tuning ones (the design's own: ``aqm design``
#: reads its specs here without importing :mod:`aqm_tuner.adapt`)
OWN_PARAMS = [
    *NETWORK_PARAMS,
    ParamSpec("coefficients", "derived", "plant coefficient convention: 'derived' (exact "
              "linearisation, W0*R0^2 s^3) or 'paper' (the paper's numeric B(s), W0*R0 s^3)",
              choices=("derived", "paper")),
    ParamSpec("w1_num", DEFAULT_W1[0], "W1(s) numerator, " + _WEIGHT_NOTE,
              min_length=1, max_length=8),
    ParamSpec("w1_den", DEFAULT_W1[1], "W1(s) denominator, " + _WEIGHT_NOTE,
              min_length=1, max_length=8),
    ParamSpec("w2_num", DEFAULT_W2[0], "W2(s) numerator, " + _WEIGHT_NOTE,
              min_length=1, max_length=8),
    ParamSpec("w2_den", DEFAULT_W2[1], "W2(s) denominator, " + _WEIGHT_NOTE,
              min_length=1, max_length=8),
    ParamSpec("sample_period", 0.01, "controller sample period the design is for (its hold "
              f"adds half of it as loop delay; 0 designs the continuous PID, otherwise at least "
              f"{_D.sample_period_min:g} s and at most R0, checked by aqm_tuner.params.check)", "s",
              min=0.0, max=_D.R0_max),
    ParamSpec("latency", 0.0, "extra loop latency the design is for (the design domain)", "s",
              min=0.0, max=_D.latency_max),
    ParamSpec("derivative_filter_tc", _TF_DEFAULT, "derivative filter time constant the design is for "
              f"(pushed to the controller with the gains; at most {_D.derivative_filter_max:g} s, "
              f"the design domain)", "s", min=0.0),
    ParamSpec("decay", 0.0, "decay rate the design guarantees: every characteristic root left "
              "of Re s = -decay (0: any stabilising PID; must be below the network's max_decay, "
              "checked by aqm_tuner.params.check)", "1/s", min=0.0, max=1e3),
    ParamSpec("gain_factor", 1.0, "calibration: static gain factor K_real / K_fluid multiplying "
              "the plant's gain (1: the fluid model; the certificate is made on the calibrated "
              "model, the result also certifies the fluid one)", "", min=_D.gain_factor_min,
              max=_D.gain_factor_max),
    ParamSpec("extra_delay", 0.0, "calibration: effective delay added to the loop delay (0: the "
              "fluid model; the loop delay sample_period/2 + latency + extra_delay is bounded by "
              "the design domain)", "s", min=0.0, max=_D.extra_delay_max),
    ParamSpec("noise_rms", 0.0, "rms of the queue samples' sample-to-sample jumps that the cost "
              "prices (noise-aware term noise_weight (sigma_p/p0)^2, docs/tuning.md section 6; "
              "0: the paper's cost; needs sample_period > 0)", "packets", min=0.0,
              max=NOISE_RMS_MAX),
    ParamSpec("noise_weight", NOISE_WEIGHT, "weight of the cost's noise-aware term", "",
              min=0.0, max=NOISE_WEIGHT_MAX),
    ParamSpec("derivative_filter_min", 0.0, "the design chooses the derivative filter time "
              "constant in [derivative_filter_min, derivative_filter_max] and pushes the one "
              f"chosen (both 0: the fixed derivative_filter_tc; else 0 < min < max <= "
              f"{_D.derivative_filter_max:g} s; not with decay > 0)", "s", min=0.0,
              max=_D.derivative_filter_max),
    ParamSpec("derivative_filter_max", 0.0, "upper end of the range in which the design "
              "chooses the derivative filter time constant (see derivative_filter_min)", "s",
              min=0.0, max=_D.derivative_filter_max),
    ParamSpec("calibration_file", "", "a calibration file of `aqm calibrate` (docs/tuning.md section "
              "16): its gain_factor, extra_delay and noise_rms replace those parameters, described "
              "against the network designed for ('': none; a file refused names its field and range)"),
    ParamSpec("calibration_network", "measured", "with a calibration_file: design for the network the "
              "router measured during the calibration ('measured': it replaces N, C, Tp) or for N, C, Tp "
              "as set ('told')", choices=("measured", "told")),
    ParamSpec("controller_node", "aqm_pid_controller", "controller node to push gains to "
              "(relative names resolve in the tuner's namespace)", read_only=True),
    ParamSpec("auto_push", True, "push every design to the controller, and re-push when the "
              "controller restarts or its gains differ from the design"),
    ParamSpec("wait_for_controller", 10.0, "how long to wait for the controller before logging "
              "that it is missing (the tuner keeps watching)", "s (wall)", min=0.0),
    ParamSpec("watch_period", 0.2, "how often the controller's gains are checked against the design",
              "s (wall)", min=0.01, max=60.0),
    ParamSpec("push_timeout", 5.0, "how long a push may take before it counts as failed",
              "s (wall)", min=0.1, max=120.0),
]


def __getattr__(name: str):
    """``TUNER_PARAMS``: :data:`OWN_PARAMS` and the self-tuning parameters (issue 17: the
    online estimate, the retune policy, the wrong-network guard and their wiring;
    :mod:`aqm_tuner.adapt`, docs/tuning.md section 17), made at the first use, so that
    importing this module does not import the estimator (``aqm design``'s start-up)."""
    if name == "TUNER_PARAMS":
        global TUNER_PARAMS
        from .adapt import ADAPT_PARAMS

        TUNER_PARAMS = OWN_PARAMS + ADAPT_PARAMS
        return TUNER_PARAMS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def check(candidate: Mapping[str, Any], changed: Mapping[str, Any] | None = None) -> str | None:
    """Cross-parameter rules of a complete set of tuner values: ``None`` or why it is refused.

    Cheap (no design): the network must have a TCP equilibrium (p0 = 2/W0^2 <= 1)
    and lie in the design domain (R0, W0, the loop: ``sample_period`` at most R0,
    ...; :class:`aqm_tuner.linear_model.DesignDomain`), which is what
    :func:`aqm_tuner.linear_model.loop_model` checks; the weights must be valid
    (:func:`aqm_tuner.cost.weights`).  For every set that passes, a stabilising
    PID exists (docs/tuning.md, section 4) and the design takes a few seconds at
    most (section 14), so a design can only fail for a set this refuses.
    ``changed`` is accepted for the :class:`aqm_common.ros.NodeParameters` veto
    signature.

    Parameters
    ----------
    candidate : mapping
        A complete set of tuner values (:data:`TUNER_PARAMS` names).
    changed : mapping, optional
        The values being changed (unused).

    Returns
    -------
    str or None
        The reason the set is refused, naming the value and the allowed range.
    """
    from .cost import weights
    from .filter_search import check_filter_range
    from .noise import check_noise

    try:
        model = plant_description(candidate)
        kw = design_inputs(candidate, model)
        weights(kw["w1"], kw["w2"])
        check_noise(model, kw["noise_rms"], kw["noise_weight"])
        tf_range = check_filter_range(kw["derivative_filter_range"])
        if tf_range is not None and kw["decay"] > 0:
            return (f"derivative_filter_min, derivative_filter_max = {tf_range[0]:g}, "
                    f"{tf_range[1]:g} s with decay = {kw['decay']:g} 1/s is not supported: "
                    "set both to 0 (a fixed derivative_filter_tc) or decay = 0")
        if kw["decay"] > 0:
            from .decay import max_decay

            md = max_decay(model)         # a few ms: the best decay rate of any PID
            if not kw["decay"] < md.sigma:
                return (f"decay = {kw['decay']:g} 1/s is out of range: must be < max_decay = "
                        f"{md.sigma:.6g} 1/s, the best decay rate any PID reaches for this network")
    except (ValueError, ArithmeticError) as exc:
        return str(exc)
    # the self-tuning values (aqm_tuner.adapt): each in range, the windows fit the sample period
    from .adapt import check_adapt_values

    return check_adapt_values(candidate, float(candidate["sample_period"]))


#: the calibration files read, by (path, modification time, size): the node checks and designs
#: with the same file many times
_CALIBRATIONS: dict = {}


def calibrated_values(values: Mapping[str, Any], calibration=None) -> Mapping[str, Any]:
    """``values`` with a ``calibration_file``'s applied (``values`` itself without one), or
    ``calibration``'s (a :class:`aqm_tuner.calibration.Calibration`) when given.

    ``calibration_network`` = ``measured``: N, C, Tp become the network the router measured
    during the calibration; ``told``: they stay.  Then ``gain_factor``, ``extra_delay`` and
    ``noise_rms`` become the file's, described against that network
    (:meth:`aqm_tuner.calibration.Calibration.design_values`).  ``q0`` stays the tuner's.
    ParameterError (a ValueError) naming the file, the field, the value and its range.
    """
    path = values.get("calibration_file", "")
    if not path and calibration is None:
        return values
    cal = calibration if calibration is not None else load_calibration_cached(path)
    out = dict(values)
    if values.get("calibration_network", "measured") == "measured":
        out.update(zip(("N", "C", "Tp"), cal.network[:3]))
    out.update(cal.design_values((out["N"], out["C"], out["Tp"], cal.network[3])))
    return out


def load_calibration_cached(path: str):
    """:func:`aqm_tuner.calibration.load_calibration`, read again only when the file changed."""
    import os

    from aqm_common.params import ParameterError

    from .calibration import load_calibration

    try:
        st = os.stat(path)
        key = (os.path.abspath(path), st.st_mtime_ns, st.st_size)
    except OSError:
        key = None
    if key is not None and key in _CALIBRATIONS:
        return _CALIBRATIONS[key]
    try:
        cal = load_calibration(path)
    except ParameterError as exc:
        raise ParameterError(f"calibration_file = {path!r}: {exc}") from None
    if key is not None:
        if len(_CALIBRATIONS) > 16:
            _CALIBRATIONS.clear()
        _CALIBRATIONS[key] = cal
    return cal


def plant_description(values: Mapping[str, Any]):
    """The plant description (:class:`aqm_tuner.linear_model.LoopModel`) of tuner values:
    the network, the coefficients, the loop and the calibration (``gain_factor``,
    ``extra_delay``; 1 and 0 when absent; a ``calibration_file``'s: :func:`calibrated_values`).
    ValueError naming a bad value."""
    from .linear_model import loop_model

    values = calibrated_values(values)
    return loop_model(values["N"], values["C"], values["Tp"], values["q0"],
                      coefficients=values["coefficients"], sample_period=values["sample_period"],
                      latency=values["latency"], derivative_filter_tc=values["derivative_filter_tc"],
                      gain_factor=values.get("gain_factor", 1.0),
                      extra_delay=values.get("extra_delay", 0.0))


def filter_range(values: Mapping[str, Any]) -> tuple[float, float] | None:
    """(derivative_filter_min, derivative_filter_max) [s], or None when both are 0 (absent)."""
    lo, hi = float(values.get("derivative_filter_min", 0.0)), float(values.get("derivative_filter_max", 0.0))
    return None if lo == 0.0 and hi == 0.0 else (lo, hi)


def design_inputs(values: Mapping[str, Any], plant=None) -> dict[str, Any]:
    """The arguments of :func:`aqm_tuner.design.design` from the tuner's parameters: the
    plant description (``plant``, built by :func:`plant_description` unless given), the
    weights, the decay rate, the noise term and the derivative filter range.

    Parameters
    ----------
    values : mapping
        Tuner values (:data:`TUNER_PARAMS` names; the calibration, noise and filter-range
        ones optional, default the plain design's).
    plant : LoopModel, optional

    Returns
    -------
    dict
        A retune can add ``previous=`` (the current design) for a warm start.
    """
    values = calibrated_values(values)
    return dict(
        plant=plant if plant is not None else plant_description(values),
        w1=(tuple(values["w1_num"]), tuple(values["w1_den"])),
        w2=(tuple(values["w2_num"]), tuple(values["w2_den"])),
        decay=values.get("decay", 0.0), noise_rms=values.get("noise_rms", 0.0),
        noise_weight=values.get("noise_weight", NOISE_WEIGHT),
        derivative_filter_range=filter_range(values),
    )


def design_kwargs(values: Mapping[str, Any]) -> dict[str, Any]:
    """Keyword arguments of the plain design (:func:`aqm_tuner.design.design` on the fluid
    plant with the paper's cost: no calibration, noise term or filter choice) from the
    tuner's parameters; :func:`design_inputs` is the design the values ask for.

    Parameters
    ----------
    values : mapping
        Tuner values (:data:`TUNER_PARAMS` names; ``decay`` optional, default 0).

    Returns
    -------
    dict
        The network, coefficients, weights, loop and decay rate.
    """
    return dict(
        N=values["N"], C=values["C"], Tp=values["Tp"], q0=values["q0"],
        coefficients=values["coefficients"],
        w1=(tuple(values["w1_num"]), tuple(values["w1_den"])),
        w2=(tuple(values["w2_num"]), tuple(values["w2_den"])),
        sample_period=values["sample_period"], latency=values["latency"],
        derivative_filter_tc=values["derivative_filter_tc"], decay=values.get("decay", 0.0),
    )


def controller_values(result: Mapping[str, Any], values: Mapping[str, Any]) -> dict[str, float]:
    """The controller parameters a design sets, pushed atomically.

    Parameters
    ----------
    result : mapping
        ``DesignResult.to_dict()`` (reads ``gains``, ``operating_point.p0`` and
        ``loop.derivative_filter_tc``: the filter the design was made for, the one it
        chose when it chose it).
    values : mapping
        The tuner's values (``q0``; ``derivative_filter_tc`` for a result without a loop).

    Returns
    -------
    dict
        kp, ki, kd, p_ff, q_ref, derivative_filter_tc.
    """
    gains = result["gains"]
    loop = result.get("loop") or {}
    return {
        "kp": float(gains["Kp"]),
        "ki": float(gains["Ki"]),
        "kd": float(gains["Kd"]),
        "p_ff": float(result["operating_point"]["p0"]),
        "q_ref": float(values["q0"]),
        "derivative_filter_tc": float(loop.get("derivative_filter_tc",
                                               values["derivative_filter_tc"])),
    }
