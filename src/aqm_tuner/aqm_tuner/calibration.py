"""The calibration file: what ``aqm calibrate`` measured, read back and checked (pure; no rclpy).

A calibration file is one JSON object (the project's JSON convention,
:mod:`aqm_common.jsonutil`) written by ``aqm calibrate``; its schema, version
:data:`VERSION`, is documented in docs/tuning.md, section 16.  :func:`load_calibration`
reads a file and checks every field (type, finiteness, range, the lengths of the
arrays and their agreement, the network's fluid operating point); anything else
raises :class:`aqm_common.params.ParameterError` naming the file, the field, the
value and the allowed range.  The result is a frozen :class:`Calibration`; its
:meth:`Calibration.design_values` are the three numbers the design takes
(``gain_factor``, ``extra_delay``, ``noise_rms``: ``aqm design --gain-factor K
--extra-delay S --noise-rms Q``, the tuner's parameters of those names), for the
network the router measured (:attr:`Calibration.network`) or converted to another
one (:meth:`Calibration.design_values` ``(network=...)``).

Version 2 records two networks: the one the user told (``told``: the tuner designed the
experiment's controller for it) and the one the router measured during the experiment
(``measured``: :class:`aqm_tuner.estimator.NetworkEstimator` on what the router
observes), which is the file's ``network``, the fluid model the fits are relative to.
Version 1 files (one network, told and measured alike) are still read.

Nothing here imports ``aqm_plant`` or ``rclpy``: the tuner node can read a file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from aqm_common.params import ParameterError, ParamSpec, validate

from .identify import Estimate, FrequencyResponse, Multisine
from .linear_model import DOMAIN, OperatingPoint, operating_point
from .network_params import NETWORK_CHOICES

__all__ = ["FORMAT", "VERSION", "READS", "NETWORK_CHOICES", "Calibration", "load_calibration",
           "calibration_from_dict", "make_calibration", "RANGES", "DESIGN_KEYS"]

#: the ``format`` of every calibration file
FORMAT = "aqm-calibration"
#: the schema version this code writes (and the versions it reads)
VERSION = 2
READS = (1, 2)
#: the values a calibration gives the design, by the design's parameter names
DESIGN_KEYS = ("gain_factor", "extra_delay", "noise_rms")
#: the two models fitted (:func:`aqm_tuner.identify.plant_response`), as the file names them
FIT_MODEL = "gain_factor K e^{-R0 s} / D(s) e^{-s (hold + extra_delay)}"
POLE_MODEL = "gain_factor pole_factor K e^{-R0 s} / D_b(s) e^{-s (hold + extra_delay)}"

#: the range of each value a file may hold: (min, max, unit, meaning)
RANGES = {
    "gain_factor": (0.01, 100.0, "", "static gain K_real / K_fluid of the fitted model"),
    "pole_factor": (0.01, 100.0, "", "TCP pole of the fitted model / the fluid model's"),
    "extra_delay": (0.0, DOMAIN.latency_max, "s", "loop delay beyond the fluid model's R0 and the hold"),
    "fit_delay": (-DOMAIN.R0_max, DOMAIN.latency_max, "s", "fitted extra delay (may be negative)"),
    "noise_rms": (0.0, 1e6, "packets", "white-equivalent queue noise at the sample period"),
    "step_rms": (0.0, 1e6, "packets", "rms of the queue noise's sample-to-sample steps"),
    "queue_rms": (0.0, 1e6, "packets", "rms of the queue's residual"),
    "sample_period": (1e-4, 10.0, "s", "sample period of the experiment"),
    "relative_rms": (0.0, 1.0, "", "excitation rms / equilibrium p"),
    "p_mean": (0.0, 1.0, "", "mean marking probability at the equilibrium"),
    "q_mean": (0.0, 1e9, "packets", "mean queue at the equilibrium"),
    "seconds": (0.0, 1e9, "s", "a duration of the experiment"),
}


def _spec(path: str, key: str, **changes) -> ParamSpec:
    lo, hi, unit, what = RANGES[key]
    kw = dict(min=lo, max=hi)
    kw.update(changes)
    default = kw.pop("default", lo if lo > 0 or not kw.get("min_exclusive") else (lo + hi) / 2)
    return ParamSpec(path, float(default), what, unit, **kw)


class _Reader:
    """Reads fields of a file's JSON object with checks; every refusal names the file and the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, text: str) -> ParameterError:
        what = f"calibration {self.source}" if self.source.startswith("<") else f"calibration file {self.source}"
        return ParameterError(f"{what}: {text}")

    def get(self, d: Mapping, key: str, path: str, kind=None):
        if not isinstance(d, Mapping):
            raise self.fail(f"{path} = {d!r} has the wrong type: must be a JSON object")
        if key not in d:
            raise self.fail(f"{path}.{key} is missing" if path else f"{key} is missing")
        v = d[key]
        name = f"{path}.{key}" if path else key
        if kind is not None and (isinstance(v, bool) or not isinstance(v, kind)):
            want = {dict: "a JSON object", list: "a list", str: "a string", int: "an integer"}.get(
                kind, getattr(kind, "__name__", str(kind)))
            raise self.fail(f"{name} = {_short(v)} has the wrong type: must be {want}")
        return v

    def number(self, d: Mapping, key: str, path: str, spec: ParamSpec) -> float:
        v = self.get(d, key, path)
        if v is None:
            raise self.fail(f"{spec.name} = null (NaN) is not finite: must be {spec.range_text()} "
                            f"({spec.description})")
        try:
            return validate(spec, v)
        except ParameterError as exc:
            raise self.fail(str(exc)) from None

    def integer(self, d: Mapping, key: str, path: str, lo: int, hi: int, what: str) -> int:
        name = f"{path}.{key}" if path else key
        return int(self.number(d, key, path, ParamSpec(name, lo, what, min=lo, max=hi)))

    def array(self, d: Mapping, key: str, path: str, spec: ParamSpec, n: int | None = None,
              allow_inf: bool = False) -> np.ndarray:
        v = self.get(d, key, path, list)
        if allow_inf:
            v = [1e300 if (isinstance(x, float) and x == math.inf) else x for x in v]
        if any(x is None for x in v):
            i = next(i for i, x in enumerate(v) if x is None)
            raise self.fail(f"{spec.name}[{i}] = null (NaN) is not finite: must be {spec.range_text()}")
        try:
            out = np.array(validate(spec, v), dtype=float)
        except ParameterError as exc:
            raise self.fail(str(exc)) from None
        if allow_inf:
            out[out >= 1e300] = math.inf
        if n is not None and out.size != n:
            raise self.fail(f"{spec.name} has {out.size} entries: must have {n}, one per excited line")
        return out

    def estimate(self, d: Mapping, key: str, path: str, range_key: str, spec: ParamSpec | None = None,
                 **changes) -> Estimate:
        """An :class:`Estimate` ({value, std, low, high}); its value's range is ``RANGES[range_key]``
        or, given, ``spec``'s (a tuner parameter's)."""
        name = f"{path}.{key}"
        e = self.get(d, key, path, dict)
        vspec = (dataclasses.replace(spec, name=f"{name}.value") if spec is not None
                 else _spec(f"{name}.value", range_key, **changes))
        value = self.number(e, "value", name, vspec)
        std = self.number(e, "std", name, ParamSpec(f"{name}.std", 0.0, "standard error", min=0.0,
                                                    max=1e12))
        lo = self.number(e, "low", name, ParamSpec(f"{name}.low", 0.0, "lower end of the interval",
                                                   min=-1e12, max=1e12))
        hi = self.number(e, "high", name, ParamSpec(f"{name}.high", 0.0, "upper end of the interval",
                                                    min=-1e12, max=1e12))
        tol = 1e-9 * max(1.0, abs(value))
        if not (lo <= value + tol and value <= hi + tol):
            raise self.fail(f"{name}: the interval [{lo!r}, {hi!r}] must hold the value {value!r}")
        return Estimate(value, std, lo, hi)


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


@dataclass(frozen=True)
class Calibration:
    """A calibration file's contents (every field checked; docs/tuning.md, section 16).

    Attributes
    ----------
    network : tuple
        (N [flows], C [packets/s], Tp [s], q0 [packets]): the network the router measured
        (N, C, Tp; q0 the set point the loop held), and the fluid model the fits are
        relative to.
    operating_point : OperatingPoint
        That fluid model's equilibrium (R0, W0, p0, K).
    model : str
        The plant model measured (``packet``, ``flows``, ``fluid``, ...).
    seed : int
        The plant's seed.
    sample_period : float
        [s].
    hold : float
        [s]: the part of the loop delay the sampled loop itself adds (half a sample
        period), which the fit's model includes.
    excitation : Multisine
        The excitation added to p.
    relative_rms : float
        Its rms over the equilibrium marking probability.
    frequency_response : FrequencyResponse
        The measured lines (the variance is std^2).
    gain_factor, extra_delay, noise_rms : Estimate
        The fit's values (extra_delay at least 0) and the queue noise as a white noise of that
        rms [packets] at the sample period, with their intervals.
    step_rms : Estimate
        [packets] The rms of the queue noise's sample-to-sample steps, sqrt 2 noise_rms: the
        ``noise_rms`` of the design's noise model (its jumps' rms; docs/tuning.md, section 6).
    fit_delay : Estimate
        The extra delay as fitted (may be negative: a plant faster than the fluid model).
    pole_fit : dict
        The three-parameter fit: ``gain_factor``, ``pole_factor``, ``extra_delay``
        (:class:`Estimate`), ``chi2``, ``dof``, ``scale``.
    fit : dict
        ``chi2``, ``dof``, ``scale`` of the two-parameter fit.
    equilibrium : dict
        ``p_mean``, ``q_mean`` of the unexcited stretch and ``gain_factor`` (an
        :class:`Estimate`): p0 / p_mean, the static gain from the equilibrium.
    queue_rms : float
        [packets], the residual queue's rms.
    controller : dict
        The controller's gains during the experiment and its rule.
    experiment : dict
        Durations [s] and counts of the experiment.
    software : dict
        Versions (str -> str).
    created : str
        When it was measured (ISO 8601).
    told : tuple
        (N, C, Tp, q0): the network the user told (the tuner designed the experiment's
        controller for it); a version 1 file's ``network``.
    measured : dict or None
        How the router measured ``network``: ``N``, ``C``, ``Tp`` (:class:`Estimate`,
        std the estimator's standard error, the interval at its z), ``window`` [s] (the
        stretch it measured over), ``samples``, ``keys`` (observation key -> what it was
        made of), ``settings`` (the estimator's time constants); None in a version 1 file.
    plant_network : tuple or None
        (N, C, Tp) the simulated plant ran (for comparison only: a real plant has none).
    source : str or None
        The file it was read from.
    """

    network: tuple
    operating_point: OperatingPoint
    model: str
    seed: int
    sample_period: float
    hold: float
    excitation: Multisine
    relative_rms: float
    frequency_response: FrequencyResponse
    gain_factor: Estimate
    extra_delay: Estimate
    noise_rms: Estimate
    fit_delay: Estimate
    pole_fit: dict
    fit: dict
    equilibrium: dict
    queue_rms: float
    controller: dict
    experiment: dict
    software: dict
    created: str
    plant_parameters: dict = field(default_factory=dict)
    told: tuple | None = None
    measured: dict | None = None
    plant_network: tuple | None = None
    source: str | None = None
    version: int = VERSION

    @property
    def step_rms(self) -> Estimate:
        r = math.sqrt(2.0)
        n = self.noise_rms
        return Estimate(r * n.value, r * n.std, r * n.low, r * n.high)

    def design_network(self, which: str = "measured") -> tuple:
        """(N, C, Tp, q0) of a design from this file: the network the router measured
        (``measured``, the default: the fits are relative to it) or the one the user told."""
        if which not in NETWORK_CHOICES:
            raise ValueError(f"calibration network = {which!r} is not allowed: must be one of "
                             + ", ".join(repr(c) for c in NETWORK_CHOICES))
        return tuple(self.network) if which == "measured" else tuple(self.told or self.network)

    def design_values(self, network=None) -> dict[str, float]:
        """``{"gain_factor", "extra_delay", "noise_rms"}``: what the design takes from this file
        (``design(..., **cal.design_values())``, the tuner parameters of those names).
        ``noise_rms`` is the design's: the rms of the queue noise's steps (:attr:`step_rms`; a
        version 1 file's ``design.noise_rms`` is the white-equivalent level, 1/sqrt 2 of it).

        For :attr:`network` (``network=None``) the fit's values.  For another network
        (N, C, Tp, q0) the same plant described against that network's fluid model: its gain
        K_real = gain_factor K the same, so gain_factor K / K_network, and its loop delay the
        same, so the extra delay R0 + fitted extra delay - R0_network (at least 0).  A
        network is more than a gain and a delay (docs/tuning.md, section 1): the conversion
        keeps the static gain and the delay, not the plant's poles.
        """
        out = {"gain_factor": self.gain_factor.value, "extra_delay": self.extra_delay.value,
               "noise_rms": self.step_rms.value}
        if network is None or np.allclose(tuple(network), tuple(self.network), rtol=1e-12, atol=0.0):
            return out
        try:
            op = operating_point(*network)
        except ValueError as exc:
            raise ValueError(f"the calibration's plant described on N, C, Tp, q0 = "
                             f"{tuple(float(x) for x in network)}: {exc}") from None
        ref = self.operating_point
        out["gain_factor"] = self.gain_factor.value * ref.K / op.K
        out["extra_delay"] = max(ref.R0 + self.fit_delay.value - op.R0, 0.0)
        return out

    def to_dict(self) -> dict:
        """The file's JSON object (:func:`calibration_from_dict` reads it back to an equal object)."""
        frf = self.frequency_response
        N, C, Tp, q0 = self.network
        op = self.operating_point
        out = {
            "format": FORMAT, "version": self.version, "created": self.created, "software": dict(self.software),
            "network": {"N": N, "C": C, "Tp": Tp, "q0": q0},
            "fluid": {"R0": op.R0, "W0": op.W0, "p0": op.p0, "K": op.K},
            "plant": {"model": self.model, "seed": self.seed, "parameters": dict(self.plant_parameters)},
            "experiment": {**self.experiment, "sample_period": self.sample_period, "hold": self.hold,
                           "periods": frf.periods, "controller": dict(self.controller)},
            "excitation": {**self.excitation.to_dict(), "relative_rms": self.relative_rms},
            "frequency_response": {"level": 0.95, "periods": frf.periods, "omega": frf.omega.tolist(),
                                   "real": frf.response.real.tolist(), "imag": frf.response.imag.tolist(),
                                   "std": frf.std.tolist(), "radius": frf.radius().tolist(),
                                   "snr_q": frf.snr_q.tolist(), "snr_p": frf.snr_p.tolist()},
            "fit": {"model": FIT_MODEL,
                    "gain_factor": self.gain_factor.to_dict(), "extra_delay": self.fit_delay.to_dict(),
                    **{k: self.fit[k] for k in ("chi2", "dof", "scale")}},
            "fit_pole": {"model": POLE_MODEL,
                         **{k: self.pole_fit[k].to_dict() for k in ("gain_factor", "pole_factor", "extra_delay")},
                         **{k: self.pole_fit[k] for k in ("chi2", "dof", "scale")}},
            "equilibrium": {"p_mean": self.equilibrium["p_mean"], "q_mean": self.equilibrium["q_mean"],
                            "gain_factor": self.equilibrium["gain_factor"].to_dict()},
            "noise": {"noise_rms": self.noise_rms.to_dict(), "queue_rms": self.queue_rms},
            "design": self.design_values(),
        }
        if self.version == 1:      # version 1's design value of the noise: the white-equivalent level
            out["design"]["noise_rms"] = self.noise_rms.value
        else:
            out["noise"]["step_rms"] = self.step_rms.to_dict()
            out["told"] = dict(zip(("N", "C", "Tp", "q0"), self.told))
            m = self.measured
            out["measured"] = {**{k: m[k].to_dict() for k in ("N", "C", "Tp")},
                               "window": list(m["window"]), "samples": m["samples"],
                               "keys": dict(m["keys"]), "settings": dict(m["settings"])}
            out["plant"]["network"] = (None if self.plant_network is None
                                       else dict(zip(("N", "C", "Tp"), self.plant_network)))
        return out


def make_calibration(*, network, model: str, seed: int, frf: FrequencyResponse, fit, pole_fit,
                     noise, excitation: Multisine, relative_rms: float, sample_period: float, hold: float,
                     equilibrium_p, equilibrium_q: float, controller: Mapping, experiment: Mapping,
                     software: Mapping[str, str], created: str,
                     plant_parameters: Mapping | None = None, told=None, measured: Mapping | None = None,
                     plant_network=None) -> Calibration:
    """The :class:`Calibration` of a measurement, built as its file is written and checked as it is read.

    ``network``: (N, C, Tp, q0), the network the router measured (``measured``: ``N``,
    ``C``, ``Tp`` as :class:`aqm_tuner.identify.Estimate`, ``window``, ``samples``,
    ``keys``, ``settings``; :attr:`Calibration.measured`), which the fits are relative
    to; ``told``: the network the user told (default ``network``); ``plant_network``:
    (N, C, Tp) of a simulated plant.  ``fit``, ``pole_fit``: :class:`aqm_tuner.identify.ModelFit` of the two-parameter
    (gain_factor, extra_delay) and the three-parameter model; ``noise``:
    :class:`aqm_tuner.identify.QueueNoise`; ``equilibrium_p`` = (mean p, its standard
    error, its dof) of the unexcited stretch, ``equilibrium_q`` its mean queue;
    ``experiment``: ``settle``, ``equilibrium``, ``duration`` [s], ``discarded_periods``,
    ``clamped_samples``.
    """
    from aqm_common.jsonutil import from_json, to_jsonable

    from .identify import LEVEL, t_quantile

    op = operating_point(*network)
    p_mean, p_err, p_dof = equilibrium_p
    k_eq = op.p0 / p_mean
    k_std = k_eq * p_err / p_mean
    tq = t_quantile(0.5 + LEVEL / 2, p_dof)
    n_std = (noise.noise_rms_high - noise.noise_rms) / t_quantile(0.5 + LEVEL / 2, frf.periods - 1)
    est = (lambda e: e.to_dict())
    r2 = math.sqrt(2.0)
    doc = {
        "format": FORMAT, "version": VERSION, "created": created, "software": dict(software),
        "network": dict(zip(("N", "C", "Tp", "q0"), (float(x) for x in network))),
        "fluid": {"R0": op.R0, "W0": op.W0, "p0": op.p0, "K": op.K},
        "plant": {"model": model, "seed": int(seed), "parameters": dict(plant_parameters or {})},
        "experiment": {**experiment, "sample_period": sample_period, "hold": hold, "periods": frf.periods,
                       "controller": dict(controller)},
        "excitation": {**excitation.to_dict(), "relative_rms": relative_rms},
        "frequency_response": {"level": LEVEL, "periods": frf.periods, "omega": frf.omega,
                               "real": frf.response.real, "imag": frf.response.imag, "std": frf.std,
                               "radius": frf.radius(), "snr_q": frf.snr_q, "snr_p": frf.snr_p},
        "fit": {"model": FIT_MODEL, "gain_factor": est(fit.parameters["gain_factor"]),
                "extra_delay": est(fit.parameters["extra_delay"]),
                "chi2": fit.chi2, "dof": fit.dof, "scale": fit.scale},
        "fit_pole": {"model": POLE_MODEL, **{k: est(pole_fit.parameters[k]) for k in ("gain_factor", "pole_factor", "extra_delay")},
                     "chi2": pole_fit.chi2, "dof": pole_fit.dof, "scale": pole_fit.scale},
        "equilibrium": {"p_mean": p_mean, "q_mean": equilibrium_q,
                        "gain_factor": {"value": k_eq, "std": k_std, "low": k_eq - tq * k_std,
                                        "high": k_eq + tq * k_std}},
        "noise": {"noise_rms": {"value": noise.noise_rms, "std": n_std, "low": noise.noise_rms_low,
                                "high": noise.noise_rms_high},
                  "step_rms": {"value": r2 * noise.noise_rms, "std": r2 * n_std, "low": r2 * noise.noise_rms_low,
                               "high": r2 * noise.noise_rms_high},
                  "queue_rms": noise.queue_rms},
        "design": {"gain_factor": fit.value("gain_factor"),
                   "extra_delay": max(fit.value("extra_delay"), 0.0), "noise_rms": r2 * noise.noise_rms},
    }
    if measured is None:         # no measured network: a version 1 file (one network, told and measured)
        doc["version"] = 1
        del doc["noise"]["step_rms"]
        doc["design"]["noise_rms"] = noise.noise_rms
    else:
        doc["told"] = dict(zip(("N", "C", "Tp", "q0"), (float(x) for x in (told if told is not None else network))))
        doc["measured"] = {**{k: est(measured[k]) for k in ("N", "C", "Tp")}, "window": list(measured["window"]),
                           "samples": int(measured["samples"]), "keys": dict(measured["keys"]),
                           "settings": dict(measured["settings"])}
        doc["plant"]["network"] = (None if plant_network is None else
                                   dict(zip(("N", "C", "Tp"), (float(x) for x in plant_network))))
    return calibration_from_dict(from_json(_dumps(to_jsonable(doc))), source="<measured now>")


def _dumps(doc) -> str:
    from aqm_common.jsonutil import dumps

    return dumps(doc)


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read and check a calibration file; :class:`ParameterError` naming the file, field, value, range."""
    from aqm_common.jsonutil import from_json

    p = Path(path)
    if p.is_dir():
        raise ParameterError(f"calibration file {str(path)!r} is a directory, not a calibration file")
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ParameterError(f"calibration file {str(path)!r} does not exist (`aqm calibrate` writes "
                             "one)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ParameterError(f"calibration file {str(path)!r} cannot be read: {exc}") from None
    try:
        doc = from_json(text)
    except ValueError as exc:
        raise ParameterError(f"calibration file {str(path)!r} is not JSON: {exc}") from None
    return calibration_from_dict(doc, source=str(path))


def calibration_from_dict(doc: Any, source: str = "<dict>") -> Calibration:
    """The :class:`Calibration` of a file's JSON object, every field checked."""
    rd = _Reader(repr(source) if not source.startswith("<") else source)
    if not isinstance(doc, Mapping):
        raise rd.fail(f"the document is {type(doc).__name__}, not a JSON object")
    fmt = rd.get(doc, "format", "", str)
    if fmt != FORMAT:
        raise rd.fail(f"format = {fmt!r} is not allowed: must be {FORMAT!r}")
    version = rd.get(doc, "version", "", int)
    if version not in READS:
        raise rd.fail(f"version = {version!r} is not supported: this version of the project reads "
                      f"versions {', '.join(map(str, READS))} (measure again with `aqm calibrate`)")
    created = rd.get(doc, "created", "", str)
    software = rd.get(doc, "software", "", dict)
    for k, v in software.items():
        if not isinstance(v, str):
            raise rd.fail(f"software.{k} = {_short(v)} has the wrong type: must be a string")
    # the network and its fluid operating point
    net = rd.get(doc, "network", "", dict)
    from .network_params import NETWORK_PARAMS

    specs = {s.name: s for s in NETWORK_PARAMS}
    network = _network_values(rd, net, "network", specs)
    try:
        op = operating_point(*network)
    except ValueError as exc:
        raise rd.fail(f"network: {exc}") from None
    fluid = rd.get(doc, "fluid", "", dict)
    for k in ("R0", "W0", "p0", "K"):
        v = rd.number(fluid, k, "fluid", ParamSpec(f"fluid.{k}", 1.0, "fluid operating point", min=0.0,
                                                   min_exclusive=True))
        want = getattr(op, k)
        if not math.isclose(v, want, rel_tol=1e-9):
            raise rd.fail(f"fluid.{k} = {v!r} does not match the network's fluid model ({k} = {want!r} "
                          f"for N = {op.N:g}, C = {op.C:g}, Tp = {op.Tp:g}, q0 = {op.q0:g})")
    plant = rd.get(doc, "plant", "", dict)
    model = rd.get(plant, "model", "plant", str)
    if not re.fullmatch(r"[a-z][a-z0-9_]*", model):
        raise rd.fail(f"plant.model = {model!r} is not allowed: must be a model name (fluid, flows, "
                      "packet, ...)")
    seed = rd.integer(plant, "seed", "plant", 0, 2 ** 63 - 1, "the plant's seed")
    params = rd.get(plant, "parameters", "plant", dict)
    # the experiment
    exp = dict(rd.get(doc, "experiment", "", dict))
    T = rd.number(exp, "sample_period", "experiment", _spec("experiment.sample_period", "sample_period"))
    hold = rd.number(exp, "hold", "experiment", ParamSpec("experiment.hold", 0.0, "the sampled loop's own "
                                                          "delay", "s", min=0.0, max=10.0))
    ctl = rd.get(exp, "controller", "experiment", dict)
    for k in ("kp", "ki", "kd"):
        rd.number(ctl, k, "experiment.controller", ParamSpec(f"experiment.controller.{k}", 0.0, "PID gain",
                                                             min=0.0, max=1e6))
    for k in ("settle", "equilibrium", "duration"):
        rd.number(exp, k, "experiment", _spec(f"experiment.{k}", "seconds", default=0.0))
    for k, hi in (("periods", 10 ** 6), ("discarded_periods", 10 ** 6), ("clamped_samples", 10 ** 12)):
        rd.integer(exp, k, "experiment", 0, hi, "a count of the experiment")
    exp_periods = exp["periods"]
    for k in ("sample_period", "hold", "controller", "periods"):
        exp.pop(k)
    # the excitation
    ex = rd.get(doc, "excitation", "", dict)
    n = rd.integer(ex, "period_samples", "excitation", 4, 10 ** 9, "samples per period")
    h = rd.get(ex, "harmonics", "excitation", list)
    if not h or not all(isinstance(k, int) and not isinstance(k, bool) and 1 <= k < n / 2 for k in h) \
            or len(set(h)) != len(h):
        raise rd.fail(f"excitation.harmonics = {_short(h)} must be distinct integers in [1, {n / 2:g}) "
                      f"(period_samples = {n})")
    L = len(h)
    amps = rd.array(ex, "amplitudes", "excitation", ParamSpec("excitation.amplitudes", (0.1,), "cosine "
                    "amplitude of a line [unit of p]", min=0.0, min_exclusive=True, max=1.0), L)
    phases = rd.array(ex, "phases", "excitation", ParamSpec("excitation.phases", (0.0,), "phase [rad]",
                      min=-1e3, max=1e3), L)
    ex_T = rd.number(ex, "sample_period", "excitation", _spec("excitation.sample_period", "sample_period"))
    if not math.isclose(ex_T, T, rel_tol=1e-12):
        raise rd.fail(f"excitation.sample_period = {ex_T!r} s must equal experiment.sample_period = {T!r} s")
    excitation = Multisine(T, n, tuple(h), tuple(amps.tolist()), tuple(phases.tolist()))
    rel = rd.number(ex, "relative_rms", "excitation", _spec("excitation.relative_rms", "relative_rms",
                                                             min_exclusive=True, default=0.1))
    # the measured lines
    fr = rd.get(doc, "frequency_response", "", dict)
    M = rd.integer(fr, "periods", "frequency_response", 2, 10 ** 6, "periods averaged")
    if exp_periods != M:
        raise rd.fail(f"experiment.periods = {exp_periods} must equal frequency_response.periods = {M}")
    omega = rd.array(fr, "omega", "frequency_response", ParamSpec("frequency_response.omega", (1.0,),
                     "excited frequency [rad/s]", min=0.0, min_exclusive=True, max=1e6), L)
    if not np.allclose(omega, excitation.omega, rtol=1e-9, atol=0.0):
        raise rd.fail("frequency_response.omega must be the excitation's lines, 2 pi harmonics / period")
    re_ = rd.array(fr, "real", "frequency_response", ParamSpec("frequency_response.real", (0.0,),
                   "real part of P(j omega) [packets]", min=-1e12, max=1e12), L)
    im_ = rd.array(fr, "imag", "frequency_response", ParamSpec("frequency_response.imag", (0.0,),
                   "imaginary part of P(j omega) [packets]", min=-1e12, max=1e12), L)
    std = rd.array(fr, "std", "frequency_response", ParamSpec("frequency_response.std", (0.0,),
                   "standard error of P(j omega) [packets]", min=0.0, max=1e12), L)
    snr = {k: rd.array(fr, k, "frequency_response", ParamSpec(f"frequency_response.{k}", (0.0,),
                                                               "signal-to-noise ratio", min=0.0),
                       L, allow_inf=True) for k in ("snr_q", "snr_p")}
    frf = FrequencyResponse(omega, re_ + 1j * im_, std ** 2, M, snr["snr_q"], snr["snr_p"])
    # the fits
    fit = rd.get(doc, "fit", "", dict)
    gain = rd.estimate(fit, "gain_factor", "fit", "gain_factor")
    fit_delay = rd.estimate(fit, "extra_delay", "fit", "fit_delay", default=0.0)
    fit_stats = _fit_stats(rd, fit, "fit", 2 * L - 2)
    pf = rd.get(doc, "fit_pole", "", dict)
    pole_fit = {"gain_factor": rd.estimate(pf, "gain_factor", "fit_pole", "gain_factor"),
                "pole_factor": rd.estimate(pf, "pole_factor", "fit_pole", "pole_factor"),
                "extra_delay": rd.estimate(pf, "extra_delay", "fit_pole", "fit_delay", default=0.0),
                **_fit_stats(rd, pf, "fit_pole", 2 * L - 3)}
    eq = rd.get(doc, "equilibrium", "", dict)
    equilibrium = {"p_mean": rd.number(eq, "p_mean", "equilibrium",
                                       _spec("equilibrium.p_mean", "p_mean", min_exclusive=True, default=0.5)),
                   "q_mean": rd.number(eq, "q_mean", "equilibrium", _spec("equilibrium.q_mean", "q_mean")),
                   "gain_factor": rd.estimate(eq, "gain_factor", "equilibrium", "gain_factor")}
    noise = rd.get(doc, "noise", "", dict)
    noise_rms = rd.estimate(noise, "noise_rms", "noise", "noise_rms")
    design_noise = noise_rms
    if version >= 2:             # the steps' rms, the design's noise level: sqrt 2 noise_rms
        design_noise = rd.estimate(noise, "step_rms", "noise", "step_rms")
        for k in ("value", "std", "low", "high"):
            want = math.sqrt(2.0) * getattr(noise_rms, k if k != "value" else "value")
            if not math.isclose(getattr(design_noise, k), want, rel_tol=1e-9, abs_tol=1e-12):
                raise rd.fail(f"noise.step_rms.{k} = {getattr(design_noise, k)!r} must be sqrt(2) "
                              f"noise.noise_rms.{k} = {want!r}")
    queue_rms = rd.number(noise, "queue_rms", "noise", _spec("noise.queue_rms", "queue_rms"))
    # the design's values: the fit's, the delay at least 0
    design = rd.get(doc, "design", "", dict)
    values = {}
    for k in DESIGN_KEYS:
        values[k] = rd.number(design, k, "design", _spec(f"design.{k}", k))
    extra_delay = Estimate(max(fit_delay.value, 0.0), fit_delay.std, max(fit_delay.low, 0.0),
                           max(fit_delay.high, 0.0))
    for k, est in (("gain_factor", gain), ("extra_delay", extra_delay), ("noise_rms", design_noise)):
        if not math.isclose(values[k], est.value, rel_tol=1e-12, abs_tol=1e-15):
            where = {"gain_factor": "fit.gain_factor", "extra_delay": "max(fit.extra_delay, 0)",
                     "noise_rms": "noise.step_rms" if version >= 2 else "noise.noise_rms"}[k]
            raise rd.fail(f"design.{k} = {values[k]!r} must equal {where}.value = {est.value!r}")
    told, measured, plant_network = tuple(network), None, None
    if version >= 2:
        told, measured, plant_network = _networks(rd, doc, plant, specs, tuple(network))
    return Calibration(tuple(network), op, model, seed, T, hold, excitation, rel, frf, gain, extra_delay,
                       noise_rms, fit_delay, pole_fit, fit_stats, equilibrium, queue_rms, dict(ctl), exp,
                       dict(software), created, dict(params), told, measured, plant_network,
                       source if not source.startswith("<") else None, version)


def _network_values(rd: _Reader, d: Mapping, where: str, specs: Mapping) -> list[float]:
    """N, C, Tp, q0 of the object ``d`` (the field ``where``), each checked against the tuner's range."""
    out = []
    for k in ("N", "C", "Tp", "q0"):
        v = rd.get(d, k, where)
        try:
            out.append(float(validate(specs[k], v if v is not None else math.nan)))
        except ParameterError as exc:
            raise rd.fail(f"{where}.{exc}") from None
    return out


def _networks(rd: _Reader, doc: Mapping, plant: Mapping, specs: Mapping, network: tuple):
    """Version 2's ``told``, ``measured`` and ``plant.network``, checked; ``network`` (the fits'
    reference) must be the measured N, C, Tp and the told q0."""
    told = _network_values(rd, rd.get(doc, "told", "", dict), "told", specs)
    m = rd.get(doc, "measured", "", dict)
    measured = {}
    for k, want in zip(("N", "C", "Tp"), network):
        spec = specs[k]
        e = rd.estimate(m, k, "measured", "measured", spec=spec)
        if not math.isclose(e.value, want, rel_tol=1e-12, abs_tol=1e-15):
            raise rd.fail(f"network.{k} = {want!r} must equal measured.{k}.value = {e.value!r} (the fits "
                          "are relative to the network the router measured)")
        measured[k] = e
    if not math.isclose(network[3], told[3], rel_tol=1e-12):
        raise rd.fail(f"network.q0 = {network[3]!r} must equal told.q0 = {told[3]!r} (the set point the "
                      "loop held)")
    window = rd.get(m, "window", "measured", list)
    if len(window) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                   and math.isfinite(x) for x in window) or not window[0] < window[1]:
        raise rd.fail(f"measured.window = {_short(window)} must be [start, end] [s] with start < end")
    measured["window"] = (float(window[0]), float(window[1]))
    measured["samples"] = rd.integer(m, "samples", "measured", 1, 10 ** 12, "observations the estimate took")
    for key in ("keys", "settings"):
        d = rd.get(m, key, "measured", dict)
        for k, v in d.items():
            ok = isinstance(v, str) if key == "keys" else (isinstance(v, (int, float, str))
                                                            and not isinstance(v, bool))
            if not ok:
                raise rd.fail(f"measured.{key}.{k} = {_short(v)} has the wrong type: must be "
                              + ("a string" if key == "keys" else "a number or a string"))
        measured[key] = dict(d)
    pn = plant.get("network") if isinstance(plant, Mapping) else None
    plant_network = None
    if pn is not None:
        vals = []
        for k in ("N", "C", "Tp"):
            v = rd.get(pn, k, "plant.network")
            try:
                vals.append(float(validate(specs[k], v if v is not None else math.nan)))
            except ParameterError as exc:
                raise rd.fail(f"plant.network.{exc}") from None
        plant_network = tuple(vals)
    return tuple(told), measured, plant_network


def _fit_stats(rd: _Reader, d: Mapping, path: str, dof: int) -> dict:
    chi2 = rd.number(d, "chi2", path, ParamSpec(f"{path}.chi2", 0.0, "weighted residual sum of squares",
                                                min=0.0))
    got = rd.integer(d, "dof", path, 1, 10 ** 6, "degrees of freedom")
    if got != dof:
        raise rd.fail(f"{path}.dof = {got!r} must be {dof} (two per line, less the parameters fitted)")
    scale = rd.number(d, "scale", path, ParamSpec(f"{path}.scale", 1.0, "standard-error scale "
                                                  "sqrt(max(1, chi2/dof))", min=1.0))
    if not math.isclose(scale, math.sqrt(max(1.0, chi2 / dof)), rel_tol=1e-9):
        raise rd.fail(f"{path}.scale = {scale!r} must be sqrt(max(1, chi2 / dof)) = "
                      f"{math.sqrt(max(1.0, chi2 / dof))!r}")
    return {"chi2": chi2, "dof": got, "scale": scale}
