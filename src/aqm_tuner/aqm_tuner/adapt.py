"""Self-tuning: when to retune from the online estimate, and the wrong-network guard.

Pure Python (no rclpy).  Two small classes, wired by the tuner node in phase 2 of
issue 17 (docs/tuning.md, section 17):

- :class:`RetunePolicy` decides, from the :class:`~aqm_tuner.estimator.NetworkEstimate`
  and the network the live gains were designed for, when to retune: at once when the
  live gains are not certified stable on the estimated network; otherwise when the
  estimate has left a band around the design network (per quantity, relative, with
  hysteresis and a dwell time) and the last retune is at least ``min_interval`` ago.
- :class:`WrongNetworkGuard` compares the estimate with the network the tuner is told
  to design for and, when they disagree beyond the estimate's interval (and a relative
  tolerance), returns a :class:`GuardFinding` naming both networks and the certificate
  of the gains on the estimated one.

The certificate is a callable ``certify(network) -> GainCertificate`` injected into
both, so they are testable without designing; in production it is
:func:`aqm_tuner.selftune.gain_certifier` (the design's stability test of the live gains
on the estimated network, on the plant description the design uses).  A deviation of Tp is measured
relative to the design's round trip ``R0 = q0/C + Tp``, not to Tp: the loop depends
on Tp through R0, and a design for Tp = 0 is valid (a relative change of Tp would be
infinite there).  Their parameters are :data:`ADAPT_PARAMS` (the tuner's, in phase 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Mapping

from aqm_common.params import ParamSpec

from .estimator import ESTIMATOR_PARAMS, Estimate, Network, NetworkEstimate, _SpecSettings

__all__ = ["RetunePolicy", "RetuneDecision", "RetuneSettings", "WrongNetworkGuard", "GuardFinding",
           "GuardSettings", "GainCertificate", "Certifier", "deviations",
           "RETUNE_PARAMS", "GUARD_PARAMS", "ESTIMATE_NODE_PARAMS", "ADAPT_PARAMS", "check_adapt_values", "QUANTITIES"]

QUANTITIES = ("N", "C", "Tp")


@dataclass(frozen=True)
class GainCertificate:
    """The live gains' certificate on one network (what a :data:`Certifier` returns).

    Attributes
    ----------
    network : Network
    stable : bool
        The certificate says stable (both of the design's stability tests agree).
    spectral_abscissa : float
        Largest real part of the characteristic roots [1/s] (NaN if not evaluated).
    reason : str
        Empty, or why no certificate could be made (the network is outside the design
        domain, or has no TCP equilibrium): then ``stable`` is False.
    """

    network: Network
    stable: bool
    spectral_abscissa: float = math.nan
    reason: str = ""

    @property
    def evaluated(self) -> bool:
        return not self.reason

    def to_dict(self) -> dict:
        return {"network": self.network.to_dict(), "stable": self.stable,
                "spectral_abscissa": self.spectral_abscissa, "reason": self.reason}

    def text(self) -> str:
        if self.reason:
            return f"cannot be certified there ({self.reason})"
        word = "certified stable" if self.stable else "NOT certified stable"
        return f"{word} there (spectral abscissa {self.spectral_abscissa:+.3g} 1/s)"


#: ``certify(network) -> GainCertificate``: the live gains on ``network``
Certifier = Callable[[Network], GainCertificate]


def deviations(estimate: Network, design: Network, q0: float) -> dict[str, float]:
    """Relative deviation of ``estimate`` from ``design`` per quantity (dimensionless).

    ``|N - N_d| / N_d``, ``|C - C_d| / C_d``, and for Tp ``|Tp - Tp_d| / R0_d`` with the
    design's ``R0_d = q0/C_d + Tp_d`` (the module docstring says why).  NaN where the
    estimate has no value.
    """
    r0 = q0 / design.C + design.Tp
    return {"N": abs(estimate.N - design.N) / design.N,
            "C": abs(estimate.C - design.C) / design.C,
            "Tp": abs(estimate.Tp - design.Tp) / r0}


# -- parameters ----------------------------------------------------------------------------------

_BAND = {"min": 0.0, "min_exclusive": True, "max": 10.0}
RETUNE_PARAMS = [
    ParamSpec("adapt", False, "retune by itself from the online network estimate "
              "(~/network_estimate): when the estimate leaves the band around the design's "
              "network, and at once when the live gains are not certified stable on it"),
    ParamSpec("retune.band_N", 0.1, "relative deviation |N - N_design| / N_design of the estimate "
              "that leaves the band", **_BAND),
    ParamSpec("retune.band_C", 0.1, "relative deviation |C - C_design| / C_design of the estimate "
              "that leaves the band", **_BAND),
    ParamSpec("retune.band_Tp", 0.1, "deviation |Tp - Tp_design| / R0_design of the estimate that "
              "leaves the band (relative to the design's round trip R0 = q0/C + Tp)", **_BAND),
    ParamSpec("retune.hysteresis", 0.5, "the estimate is back inside the band below (1 - "
              "hysteresis) times the band", min=0.0, max=1.0, max_exclusive=True),
    ParamSpec("retune.dwell", 3.0, "the estimate must stay outside the band this long before a "
              "retune", "s", min=0.0, max=3600.0),
    ParamSpec("retune.min_interval", 5.0, "least time between two band retunes (a retune for "
              "gains not certified on the estimate does not wait)", "s", min=0.0, max=3600.0),
    ParamSpec("retune.recheck", 0.02, "the live gains' certificate is computed again when the "
              "estimate has moved by this relative deviation since the last check", min=0.0,
              max=1.0),
    ParamSpec("retune.period", 0.5, "how often the tuner runs the policy on the newest estimate "
              "(in the telemetry's simulated time, so that a lockstep run decides at the same "
              "samples as the in-process loop)", "s", min=0.01, max=60.0),
]
GUARD_PARAMS = [
    ParamSpec("guard.tolerance", 0.1, "the told network and the estimate disagree when a "
              "quantity's deviation (as retune.band_*) exceeds this and the told value lies "
              "outside the estimate's interval", min=0.0, max=10.0),
]
#: the tuner node's wiring of the estimate (phase 2)
ESTIMATE_NODE_PARAMS = [
    ParamSpec("plant_node", "aqm_plant", "plant node whose ~/telemetry feeds the network estimate "
              "(relative names resolve in the tuner's namespace)", read_only=True),
    ParamSpec("network_estimate_period", 0.1, "how often ~/network_estimate is published (0: "
              "after every telemetry sample)", "s", min=0.0, max=60.0),
    ParamSpec("hold_plant", False, "lockstep runs: hold the plant (its pause_at parameter) at every "
              "decision of the policy until that decision's retune is live, so that an adaptive run "
              "is reproducible (`aqm run --adapt` sets it in lockstep; the plant must start with "
              "pause_at = retune.period)", read_only=True),
]
#: every parameter of self-tuning (the tuner registers these in phase 2)
ADAPT_PARAMS = ESTIMATOR_PARAMS + RETUNE_PARAMS + GUARD_PARAMS + ESTIMATE_NODE_PARAMS
_SPECS = {s.name: s for s in ADAPT_PARAMS}
_NODE_NAMES = {s.name for s in ESTIMATE_NODE_PARAMS}


@dataclass(frozen=True)
class RetuneSettings(_SpecSettings):
    """The retune policy's parameters (``retune.*``; validated, :class:`ParameterError`
    naming value and range)."""

    band_N: float = _SPECS["retune.band_N"].default
    band_C: float = _SPECS["retune.band_C"].default
    band_Tp: float = _SPECS["retune.band_Tp"].default
    hysteresis: float = _SPECS["retune.hysteresis"].default
    dwell: float = _SPECS["retune.dwell"].default
    min_interval: float = _SPECS["retune.min_interval"].default
    recheck: float = _SPECS["retune.recheck"].default
    period: float = _SPECS["retune.period"].default

    PREFIX: ClassVar[str] = "retune."
    SPECS: ClassVar[tuple] = tuple(RETUNE_PARAMS)

    def band(self, quantity: str) -> float:
        return getattr(self, "band_" + quantity)


@dataclass(frozen=True)
class GuardSettings(_SpecSettings):
    """The guard's parameters (``guard.*``)."""

    tolerance: float = _SPECS["guard.tolerance"].default

    PREFIX: ClassVar[str] = "guard."
    SPECS: ClassVar[tuple] = tuple(GUARD_PARAMS)


def check_adapt_values(values: Mapping[str, Any], sample_period: float) -> str | None:
    """Cross-parameter rules of the self-tuning parameters: ``None`` or why refused.

    Each value is validated against :data:`ADAPT_PARAMS` (the message names value and
    range), and the estimator's windows must fit the telemetry's ``sample_period`` [s]
    (:meth:`~aqm_tuner.estimator.EstimatorSettings.check_sample_period`).  For the
    tuner's veto in phase 2.
    """
    from aqm_common.params import ParameterError, validate_all

    from .estimator import EstimatorSettings

    try:
        validate_all(ESTIMATE_NODE_PARAMS, {k: v for k, v in values.items() if k in _NODE_NAMES})
        est = EstimatorSettings.from_values(values)
        RetuneSettings.from_values(values)
        GuardSettings.from_values(values)
    except ParameterError as exc:
        return str(exc)
    return est.check_sample_period(sample_period)


# -- the retune policy ------------------------------------------------------------------------------

RETUNE_UNCERTIFIED = "uncertified"
RETUNE_BAND = "band"


@dataclass(frozen=True)
class RetuneDecision:
    """What :meth:`RetunePolicy.decide` decided.

    Attributes
    ----------
    retune : bool
        Design now for ``network``.
    reason : str
        ``uncertified`` (retune: the live gains are not certified stable on the
        estimate), ``band`` (retune: the estimate left the band), or why not:
        ``inside``, ``dwell`` (outside, not yet for ``dwell`` s), ``interval`` (the last
        retune is less than ``min_interval`` ago), ``pending`` (a retune is under way),
        ``not live`` (N, C or Tp not live), ``not certifiable`` (the estimated
        network has no certificate: outside the design domain).
    network : Network
        The estimated network (what a retune designs for).
    deviations : dict
        Relative deviation per quantity (:func:`deviations`).
    outside : tuple of str
        The quantities outside the band (with hysteresis).
    certificate : GainCertificate or None
        The live gains on the estimated network, if checked.
    t : float
        When [s].
    detail : str
        One line for a log.
    """

    retune: bool
    reason: str
    network: Network
    deviations: dict = field(default_factory=dict)
    outside: tuple = ()
    certificate: GainCertificate | None = None
    t: float = math.nan
    detail: str = ""

    def to_dict(self) -> dict:
        return {"retune": self.retune, "reason": self.reason, "network": self.network.to_dict(),
                "deviations": dict(self.deviations), "outside": list(self.outside),
                "certificate": self.certificate.to_dict() if self.certificate else None,
                "t": self.t, "detail": self.detail}


def _significant(est: Estimate, design_value: float) -> bool:
    """The design's value lies outside the estimate's interval."""
    return not est.covers(design_value)


class _CertificateCache:
    """The certifier, called again only when the design or the estimate moved by ``recheck``."""

    def __init__(self, certify: Certifier | None, calls: int = 0) -> None:
        self.certify = certify
        self._key: tuple | None = None
        self._network: Network | None = None
        self.value: GainCertificate | None = None
        self.calls = calls

    def get(self, network: Network, design: Network, q0: float, recheck: float) -> GainCertificate | None:
        if self.certify is None:
            return None
        key = (design.N, design.C, design.Tp, q0)
        if (self.value is None or key != self._key or
                max(deviations(network, self._network, q0).values()) > recheck):
            self.value = self.certify(network)
            self.calls += 1
            self._key, self._network = key, network
        return self.value


class RetunePolicy:
    """When to retune from the estimate (see the module docstring).

    Parameters
    ----------
    settings : RetuneSettings, optional
    certify : Certifier, optional
        The live gains' certificate on a network; None: no immediate retunes, the
        band only.

    Call :meth:`decide` with each new estimate (the tuner: every ``retune.period``);
    when it says ``retune``, the caller designs for its ``network`` and calls
    :meth:`finished` once that design is live (or failed).  Until then no other
    retune is asked for.  The decision is a pure function of the calls made (no clock
    of its own: ``now`` is the estimate's time or the caller's).
    """

    def __init__(self, settings: RetuneSettings | None = None, certify: Certifier | None = None) -> None:
        self.settings = settings if settings is not None else RetuneSettings()
        self._cert = _CertificateCache(certify)
        self._outside: dict[str, bool] = dict.fromkeys(QUANTITIES, False)
        self._outside_since = math.nan
        self._last_retune = -math.inf
        self.pending: Network | None = None
        self.retunes = 0

    @property
    def certificate_checks(self) -> int:
        """How often the certifier was called."""
        return self._cert.calls

    def set_certifier(self, certify: Certifier | None) -> None:
        """New live gains: their certifier (the next decision certifies them again)."""
        self._cert = _CertificateCache(certify, self._cert.calls)

    def finished(self, ok: bool = True, certify: Certifier | None = None) -> None:
        """The retune asked for is done (its gains are live, ``certify`` is their
        certifier) or failed (``ok`` False: the old gains stay, and so does their
        certifier)."""
        self.pending = None
        if ok:
            self._outside = dict.fromkeys(QUANTITIES, False)
            self._outside_since = math.nan
            if certify is not None:
                self.set_certifier(certify)

    def decide(self, estimate: NetworkEstimate, design: Network, q0: float,
               now: float | None = None) -> RetuneDecision:
        """Retune now, or why not.

        Parameters
        ----------
        estimate : NetworkEstimate
        design : Network
            The network the live gains were designed for.
        q0 : float
            The design's queue set point [packets] (the scale of Tp's deviation).
        now : float, optional
            Time [s] (default: the estimate's).
        """
        s = self.settings
        now = estimate.t if now is None else float(now)
        net = estimate.network
        dev = deviations(net, design, q0)

        def decision(retune, reason, detail, outside=(), cert=None):
            if retune:
                self.pending = net
                self._last_retune = now
                self.retunes += 1
            return RetuneDecision(retune, reason, net, dev, tuple(outside), cert, now, detail)

        if self.pending is not None:
            return decision(False, "pending", f"a retune for {self.pending} is under way")
        not_live = estimate.not_live()
        if not_live:
            return decision(False, "not live", ", ".join(
                f"{q} {getattr(estimate, q).state}" for q in not_live))
        # the band, with hysteresis: out above band, back in below (1 - hysteresis) band
        for q in QUANTITIES:
            band = s.band(q)
            d = dev[q]
            if self._outside[q]:
                self._outside[q] = not d < band * (1.0 - s.hysteresis)
            else:
                self._outside[q] = d > band and _significant(getattr(estimate, q), getattr(design, q))
        outside = tuple(q for q in QUANTITIES if self._outside[q])
        if outside:
            if self._outside_since != self._outside_since:
                self._outside_since = now
        else:
            self._outside_since = math.nan
        cert = self._cert.get(net, design, q0, s.recheck)
        if cert is not None and not cert.evaluated:
            return decision(False, "not certifiable", f"the estimate {net} {cert.text()}", outside, cert)
        if cert is not None and not cert.stable:
            return decision(True, RETUNE_UNCERTIFIED, f"the live gains (designed for {design}) on "
                            f"the estimated network {net}: {cert.text()}", outside, cert)
        if not outside:
            return decision(False, "inside", "the estimate is inside the band", outside, cert)
        what = ", ".join(f"{q} {dev[q]:.1%}" for q in outside)
        if now - self._outside_since < s.dwell:
            return decision(False, "dwell", f"outside ({what}) for {now - self._outside_since:.3g} s "
                            f"< dwell {s.dwell:g} s", outside, cert)
        if now - self._last_retune < s.min_interval:
            return decision(False, "interval", f"outside ({what}); last retune "
                            f"{now - self._last_retune:.3g} s ago < min_interval {s.min_interval:g} s",
                            outside, cert)
        return decision(True, RETUNE_BAND, f"the estimate {net} left the band around the design "
                        f"network {design} ({what})", outside, cert)


# -- the wrong-network guard ------------------------------------------------------------------------

@dataclass(frozen=True)
class GuardFinding:
    """The told network and the estimate disagree (:meth:`WrongNetworkGuard.check`).

    Attributes
    ----------
    told : Network
        The network the tuner is told to design for.
    estimated : Network
        The estimate.
    intervals : dict
        ``{quantity: (low, high)}`` of the estimate.
    disagree : tuple of str
        The quantities that disagree.
    deviations : dict
        Relative deviation per quantity (:func:`deviations`; Tp relative to R0).
    certificate : GainCertificate or None
        The gains designed for ``told`` on ``estimated``.
    new : bool
        Not reported before: the first finding for this told network and set of
        disagreeing quantities (the tuner logs a warning for these).
    t : float
    """

    told: Network
    estimated: Network
    intervals: dict
    disagree: tuple
    deviations: dict
    certificate: GainCertificate | None
    new: bool
    t: float

    def message(self) -> str:
        """The warning: both networks and the certificate of the gains on the estimated one."""
        est = ", ".join(
            f"{q} = {getattr(self.estimated, q):.4g} [{lo:.4g}, {hi:.4g}]{unit}"
            for (q, unit), (lo, hi) in zip((("N", ""), ("C", " packets/s"), ("Tp", " s")),
                                           (self.intervals[q] for q in QUANTITIES)))
        text = (f"the network the tuner designs for ({self.told}) disagrees with the estimated "
                f"network ({est}) in {', '.join(self.disagree)}")
        if self.certificate is not None:
            text += f"; the gains designed for the told network are {self.certificate.text()}"
        return text

    def to_dict(self) -> dict:
        return {"told": self.told.to_dict(), "estimated": self.estimated.to_dict(),
                "intervals": {q: list(v) for q, v in self.intervals.items()},
                "disagree": list(self.disagree), "deviations": dict(self.deviations),
                "certificate": self.certificate.to_dict() if self.certificate else None,
                "t": self.t, "message": self.message()}


class WrongNetworkGuard:
    """Warns when the network the tuner is told differs from the estimated one.

    Parameters
    ----------
    settings : GuardSettings, optional
    certify : Certifier, optional
        The gains designed for the told network, on a network (None: the finding has
        no certificate).

    :meth:`check` returns None while they agree (or while N, C, Tp are not all live:
    an estimate that is not live proves nothing), else a :class:`GuardFinding`, whose
    ``new`` is true the first time for a told network and set of disagreeing
    quantities (again after an agreement, and after new live gains: :meth:`set_certifier`).
    The certificate is computed when the finding is new, or when the estimate has moved by
    ``recheck`` since.
    """

    def __init__(self, settings: GuardSettings | None = None, certify: Certifier | None = None,
                 recheck: float = _SPECS["retune.recheck"].default) -> None:
        self.settings = settings if settings is not None else GuardSettings()
        self._cert = _CertificateCache(certify)
        self.recheck = float(recheck)
        self._reported: tuple | None = None

    def set_certifier(self, certify: Certifier | None) -> None:
        """New live gains: their certifier (the next finding is certified again, and new)."""
        self._cert = _CertificateCache(certify, self._cert.calls)
        self._reported = None

    @property
    def certificate_checks(self) -> int:
        """How often the certifier was called."""
        return self._cert.calls

    def check(self, estimate: NetworkEstimate, told: Network, q0: float) -> GuardFinding | None:
        """A finding if ``told`` and the estimate disagree, else None (see the class)."""
        if not estimate.live:
            return None
        net = estimate.network
        dev = deviations(net, told, q0)
        tol = self.settings.tolerance
        disagree = tuple(q for q in QUANTITIES
                         if dev[q] > tol and _significant(getattr(estimate, q), getattr(told, q)))
        if not disagree:
            self._reported = None
            return None
        key = (told.N, told.C, told.Tp, q0, disagree)
        new = key != self._reported
        self._reported = key
        cert = self._cert.get(net, told, q0, self.recheck)
        intervals = {q: (getattr(estimate, q).low, getattr(estimate, q).high) for q in QUANTITIES}
        return GuardFinding(told, net, intervals, disagree, dev, cert, new, estimate.t)
