"""The results of a design: small typed objects, JSON-ready through ``to_dict()``.

:class:`DesignResult` (:func:`aqm_tuner.design.design`), :class:`Evaluation`
(:func:`aqm_tuner.design.evaluate`), :class:`Certificate`
(:func:`aqm_tuner.design.certify`) and the search log (:class:`SearchLog`,
:class:`StartRun`); frozen dataclasses whose docstrings name the units
(python-control style).  The JSON forms use :mod:`aqm_common.jsonutil` (NaN -> null,
infinities -> "inf").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from operator import attrgetter

from aqm_common.jsonutil import to_jsonable

from .cost import Weights
from .decay import MaxDecay
from .filter_search import FilterSearch
from .linear_model import Gains, LoopModel, NormalisedGains, OperatingPoint
from .margins import Margins

__all__ = ["NotStabilisable", "Certificate", "StartRun", "SearchLog", "DesignResult", "Evaluation"]


class NotStabilisable(ValueError):
    """No PID controller stabilises the loop; the message says why."""


@dataclass(frozen=True)
class Certificate:
    """Stability and performance of the loop at one point (:func:`aqm_tuner.design.certify`).

    Attributes
    ----------
    psi : float
        The mixed sensitivity sup_w |W1 S|^2 + |W2 T|^2 (dimensionless).
    psi_peak_omega : float
        Frequency where Psi is attained [rad/s]; inf when it is the limit w -> inf.
    psi_limit : float
        lim_{w -> inf} of the cost (nan for a digital loop: its band ends at pi/T).
    spectral_abscissa : float
        Largest real part of the characteristic roots [1/s] (of the continuous
        surrogate for a digital loop, see :meth:`LoopModel.quasi_polynomial`).
    rightmost_roots : tuple of complex
        The rightmost characteristic roots [1/s], upper half plane, Newton-polished.
    unstable_roots : int
        Closed-loop roots in the right half plane by the Nyquist count (-1: undecided).
    stable : bool
        True only if the Nyquist count is 0 and the spectral abscissa is < 0.
    margins : Margins
    decay : float
        The decay rate sigma [1/s] certified (0: plain stability).
    decay_roots : int
        Characteristic roots with Re s > -decay by the argument principle on the
        shifted line (:func:`aqm_tuner.decay.shifted_counts`; equals
        ``unstable_roots`` for decay 0 of a continuous loop; -1: undecided).
    decay_met : bool
        ``decay_roots`` is 0 and the spectral abscissa is <= -decay.
    noise_gain : float
        The H2 norm of C S over the digital band [1/packet]: the rms of p per packet
        rms of the queue samples' jumps (:mod:`aqm_tuner.noise`); nan for a
        continuous loop.
    noise_rms : float
        The queue-sample noise the cost priced [packets rms at the sample period]
        (0: none).
    noise_term : float
        The cost's noise term nu = noise_weight (noise_rms noise_gain / p0)^2
        (dimensionless; 0 without noise).

    ``cost`` (Psi + noise_term, what the design minimises) and ``p_noise_rms``
    (noise_rms noise_gain: the rms of p the noise causes) are properties.
    """

    psi: float
    psi_peak_omega: float
    psi_limit: float
    spectral_abscissa: float
    rightmost_roots: tuple
    unstable_roots: int
    stable: bool
    margins: Margins
    decay: float = 0.0
    decay_roots: int = 0
    decay_met: bool = True
    noise_gain: float = math.nan
    noise_rms: float = 0.0
    noise_term: float = 0.0

    @property
    def cost(self) -> float:
        """Psi + noise_term: the cost the design minimises (Psi without a noise level)."""
        return self.psi + self.noise_term

    @property
    def p_noise_rms(self) -> float:
        """rms of p caused by the queue-sample noise (noise_rms noise_gain; 0 without noise)."""
        return self.noise_rms * self.noise_gain if self.noise_rms > 0 else 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict; roots as [re, im] pairs."""
        return to_jsonable({
            "psi": self.psi, "psi_peak_omega": self.psi_peak_omega, "psi_limit": self.psi_limit,
            "spectral_abscissa": self.spectral_abscissa,
            "rightmost_roots": [[float(v.real), float(v.imag)] for v in self.rightmost_roots],
            "unstable_roots": self.unstable_roots, "stable": self.stable,
            "margins": self.margins.to_dict(), "decay": self.decay,
            "decay_roots": self.decay_roots, "decay_met": self.decay_met,
            "cost": self.cost, "noise_gain": self.noise_gain, "noise_rms": self.noise_rms,
            "noise_term": self.noise_term, "p_noise_rms": self.p_noise_rms})


@dataclass(frozen=True)
class StartRun:
    """One local descent of the search.

    Attributes
    ----------
    start : NormalisedGains
        The start point.
    start_psi_grid : float
        Its Psi on the screening grid (a lower bound of its Psi).
    x : NormalisedGains
        Where the descent ended.
    psi : float
        The cost there (Psi, plus the noise term when the design prices noise).
    iterations : int
    converged : bool
    joined : bool
        It stopped on reaching an earlier start's optimum (within 1e-3 of the
        region's size in r, Psi within 1e-6): the starts agree.
    """

    start: NormalisedGains
    start_psi_grid: float
    x: NormalisedGains
    psi: float
    iterations: int
    converged: bool
    joined: bool = False

    def to_dict(self) -> dict:
        return to_jsonable({"start": self.start.to_dict(), "start_psi_grid": self.start_psi_grid,
                            "x": self.x.to_dict(), "psi": self.psi,
                            "iterations": self.iterations, "converged": self.converged,
                            "joined": self.joined})


@dataclass(frozen=True)
class SearchLog:
    """How the global minimum was found.

    Attributes
    ----------
    slices : int
        Region slices (fixed r1) computed.
    start_points : int
        Candidate start points that passed the stability test.
    starts : tuple of StartRun
        Every local descent (they agree at the global minimum).
    warm_start : bool
        The search was one descent from the previous design's gains
        (:func:`aqm_tuner.design.design` ``previous``), not the search over the whole region.
    polish : StartRun or None
        A decay-constrained design's last descent: from the best start's end with the roots
        held the finer ``POLISH_MARGIN`` inside the line (:mod:`aqm_tuner.decay_design`).
    """

    slices: int
    start_points: int
    starts: tuple = ()
    warm_start: bool = False
    polish: StartRun | None = None

    def to_dict(self) -> dict:
        return {"slices": self.slices, "start_points": self.start_points,
                "starts": [s.to_dict() for s in self.starts], "warm_start": self.warm_start,
                "polish": self.polish.to_dict() if self.polish else None}


def _certificate_field(name: str, doc: str) -> property:
    """A read-only property that is ``self.certificate.<name>``."""
    return property(attrgetter(f"certificate.{name}"), doc=doc)


class _Certified:
    """The certificate's fields as properties of a result that holds ``certificate``."""

    psi = _certificate_field("psi", "Psi at the point (float, dimensionless).")
    cost = _certificate_field(
        "cost", "The cost minimised: Psi plus the noise term (float, dimensionless).")
    stable = _certificate_field(
        "stable", "Both stability tests agree: no closed-loop root in Re s >= 0 (bool).")
    spectral_abscissa = _certificate_field(
        "spectral_abscissa", "Largest real part of the characteristic roots (float) [1/s].")
    unstable_roots = _certificate_field(
        "unstable_roots", "Nyquist count of closed-loop roots in the right half plane (int).")
    margins = _certificate_field("margins", "Gain, phase and delay margins (:class:`Margins`).")


@dataclass(frozen=True)
class DesignResult(_Certified):
    """The certified optimum of one design (:func:`aqm_tuner.design.design`).

    Attributes
    ----------
    operating_point : OperatingPoint
        The network and its equilibrium (R0 [s], W0 [packets], p0, K [packets]).
    r : NormalisedGains
        The optimum in the paper's normalised coordinates (dimensionless).
    gains : Gains
        The optimum as Kp [1/packet], Ki [1/(packet s)], Kd [s/packet].
    certificate : Certificate
        Psi, the rightmost roots and the Nyquist count, the margins at the optimum.
    r1_range : tuple of float
        (low, high): the interval of r1 = K Kp with a stable cell.
    r1_intervals : tuple of tuple
        Every such interval (one for every network seen so far).
    seconds : float
        Wall time of the design [s].
    coefficients : str
        "derived" or "paper".
    loop : dict
        {sample_period, latency, derivative_filter_tc, tau} [s].
    weights : Weights
    search : SearchLog
    max_decay : MaxDecay or None
        The best decay rate any PID reaches for this loop, and a PID reaching it
        (:func:`aqm_tuner.decay.max_decay`).
    decay_networks : tuple of NetworkDecay
        The decay certificate on each further network (``decay_networks``).
    plant : LoopModel or None
        The plant description the design was made and certified on (with the
        derivative filter chosen, when the design chose it).
    fluid : Certificate or None
        The same gains (Kp, Ki, Kd) certified on the fluid model of that plant (no gain
        factor, no extra delay); None when the plant is the fluid model (then
        ``certificate`` is that).
    noise_weight : float
        The weight of the cost's noise term.
    filter_search : FilterSearch or None
        How the derivative filter was chosen (None: a fixed filter).

    ``psi``, ``cost``, ``stable``, ``spectral_abscissa``, ``margins``, ``decay`` ... are
    the certificate's (properties).  :meth:`to_dict` is the JSON form (``aqm design
    --json``, the tuner's published design): the keys above with the
    certificate's fields at the top level.
    """

    operating_point: OperatingPoint
    r: NormalisedGains
    gains: Gains
    certificate: Certificate
    r1_range: tuple
    r1_intervals: tuple
    seconds: float
    coefficients: str
    loop: dict
    weights: Weights
    search: SearchLog = field(default_factory=lambda: SearchLog(0, 0))
    max_decay: MaxDecay | None = None
    decay_networks: tuple = ()
    plant: LoopModel | None = None
    fluid: Certificate | None = None
    noise_weight: float = 0.0
    filter_search: FilterSearch | None = None

    decay = _certificate_field(
        "decay", "The decay rate (float) [1/s] the design guarantees (0: plain stability).")

    @property
    def fluid_certificate(self) -> Certificate:
        """The certificate of the gains on the fluid model (``certificate`` when uncalibrated)."""
        return self.fluid if self.fluid is not None else self.certificate

    def to_dict(self) -> dict:
        """JSON-ready dict (the contract of ``aqm design --json`` and the tuner node)."""
        return to_jsonable({
            "operating_point": self.operating_point.to_dict(),
            "r": self.r.to_dict(), "gains": self.gains.to_dict(),
            **self.certificate.to_dict(),
            "r1_range": list(self.r1_range),
            "r1_intervals": [list(v) for v in self.r1_intervals],
            "seconds": self.seconds, "coefficients": self.coefficients, "loop": dict(self.loop),
            "weights": self.weights.to_dict(), "search": self.search.to_dict(),
            "max_decay": self.max_decay.sigma if self.max_decay else None,
            "max_decay_r": self.max_decay.r.to_dict() if self.max_decay else None,
            "max_decay_method": self.max_decay.method if self.max_decay else None,
            "decay_networks": [n.to_dict() for n in self.decay_networks],
            **_plant_keys(self.plant, self.fluid, self.noise_weight),
            "derivative_filter": (self.filter_search.to_dict() if self.filter_search else None)})


def _plant_keys(plant: LoopModel | None, fluid: Certificate | None, noise_weight: float) -> dict:
    """The plant description's keys of a result's JSON form: ``plant`` (its inputs),
    ``calibration`` and ``fluid`` (the certificate on the fluid model; null when the
    plant is the fluid model), ``noise_weight``."""
    return {"plant": plant.description() if plant is not None else None,
            "calibration": (plant.calibration_dict() if plant is not None
                            else {"gain_factor": 1.0, "extra_delay": 0.0, "calibrated": False}),
            "fluid": fluid.to_dict() if fluid is not None else None,
            "noise_weight": noise_weight}


@dataclass(frozen=True)
class Evaluation(_Certified):
    """One point (r0, r1, r2) of a network evaluated and certified (:func:`aqm_tuner.design.evaluate`).

    Attributes
    ----------
    r : NormalisedGains
    gains : Gains
        Kp [1/packet], Ki [1/(packet s)], Kd [s/packet].
    operating_point : OperatingPoint
    certificate : Certificate
    coefficients : str
    loop : dict
        {sample_period, latency, derivative_filter_tc, tau} [s].
    weights : Weights
    plant : LoopModel or None
        The plant description evaluated on.
    fluid : Certificate or None
        The same gains on its fluid model (None: the plant is the fluid model).
    noise_weight : float

    ``psi``, ``cost``, ``stable``, ``spectral_abscissa``, ``unstable_roots``,
    ``margins``: the certificate's.
    """

    r: NormalisedGains
    gains: Gains
    operating_point: OperatingPoint
    certificate: Certificate
    coefficients: str
    loop: dict
    weights: Weights
    plant: LoopModel | None = None
    fluid: Certificate | None = None
    noise_weight: float = 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict (``aqm evaluate --json``)."""
        op = self.operating_point
        return to_jsonable({
            "r": self.r.to_dict(), "gains": self.gains.to_dict(),
            "operating_point": {"R0": op.R0, "W0": op.W0, "p0": op.p0, "K": op.K},
            "coefficients": self.coefficients, "loop": dict(self.loop),
            "weights": self.weights.to_dict(), **self.certificate.to_dict(),
            **_plant_keys(self.plant, self.fluid, self.noise_weight)})
