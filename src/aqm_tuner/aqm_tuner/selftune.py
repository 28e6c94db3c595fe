"""The self-tuning loop's bookkeeping: what the tuner node and the in-process loop share.

Pure Python (no rclpy).  A :class:`SelfTuner` holds the online estimator
(:mod:`aqm_tuner.estimator`), the retune policy and the wrong-network guard
(:mod:`aqm_tuner.adapt`), the live design they judge, and the schedule of the
decisions: every ``retune.period`` seconds of telemetry time, *before* the first
sample at or after that time, on the estimate of the samples before it.  Both loops
call it the same way, so a lockstep ROS run and ``aqm_bringup.closed_loop.simulate``
decide at the same samples on the same estimates, and design the same networks::

    st = SelfTuner(tuner_values)
    st.designed(result, tuner_values)          # the live design (its certifier)
    for each sample (t_ns, telemetry):
        if st.due(t_ns):                       # in-process: before the sample at t_ns
            d = st.decide(told=Network(N, C, Tp))
            if d.retune: design for d.network; st.designed(new, values) (or st.failed())
        estimate = st.observe(t_ns, telemetry)

(the node learns the plant's sample period from the telemetry stamps and asks
:meth:`due` for the sample after the one it just observed).  A decision names the
estimated network it designs for (:meth:`Decision.request_values`); the network the user
told the tuner stays what it is.  With ``adapt`` off only the guard runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from aqm_common.timeutil import sec_to_ns

from .adapt import (Certifier, GainCertificate, GuardFinding, GuardSettings, RetuneDecision,
                    RetunePolicy, RetuneSettings, WrongNetworkGuard)
from .estimator import EstimatorSettings, Network, NetworkEstimate, NetworkEstimator, NetworkObservation

__all__ = ["SelfTuner", "Decision", "gain_certifier", "design_certifier", "told_network"]


def gain_certifier(gains: Mapping[str, float], values: Mapping[str, Any]) -> Certifier:
    """The production certifier: the live gains evaluated on a network.

    Parameters
    ----------
    gains : mapping
        ``Kp`` [1/packet], ``Ki`` [1/(packet s)], ``Kd`` [s/packet] (a design's ``gains``).
    values : mapping
        The tuner's values the gains were designed with (:data:`aqm_tuner.params.TUNER_PARAMS`
        names: q0, the loop, the calibration, the weights, the coefficients; N, C, Tp are
        replaced; ``derivative_filter_tc`` the filter the design was made for, the one it
        chose when it had a range).

    Returns
    -------
    Certifier
        ``certify(network)``: the stability test of the design's certificate
        (:func:`aqm_tuner.design.certify`: the rightmost characteristic roots and the Nyquist
        count agree that no root is unstable) of (Kp, Ki, Kd) on the plant description the
        design uses (:func:`aqm_tuner.params.plant_description`: the loop and the
        calibration's gain factor and extra delay) at ``network`` with the design's q0 (a
        few tens of ms); a network the design refuses (outside its domain, no equilibrium,
        gains outside the point box) gives a certificate with the reason.
    """
    import numpy as np

    from .design import check_point
    from .params import plant_description
    from .roots import QuasiPolynomial, rightmost_roots
    from .stability import nyquist_counts

    kp, ki, kd = (float(gains[k]) for k in ("Kp", "Ki", "Kd"))
    base = dict(values)

    def certify(network: Network) -> GainCertificate:
        try:
            model = plant_description({**base, "N": network.N, "C": network.C, "Tp": network.Tp})
            r = model.normalised(kp, ki, kd)
            check_point(model, r.r0, r.r1, r.r2)
            # the stability part of the design's certificate (design.certify): the rightmost
            # roots of the characteristic quasi-polynomial and the Nyquist count must agree
            roots = rightmost_roots(QuasiPolynomial.from_terms(model.quasi_polynomial(r.r0, r.r1, r.r2)),
                                    count=6)
            alpha = float(np.max(roots.real)) if roots.size else -math.inf
            z = int(nyquist_counts(model, np.array([[r.r0, r.r1, r.r2]]))[0])
        except (ValueError, ArithmeticError) as exc:
            return GainCertificate(network, False, math.nan, str(exc))
        return GainCertificate(network, bool(z == 0 and alpha < 0), alpha)

    return certify


def told_network(values: Mapping[str, Any]) -> Network:
    """The network the tuner's values tell it to design for."""
    return Network(float(values["N"]), float(values["C"]), float(values["Tp"]))


def design_certifier(result: Mapping[str, Any], values: Mapping[str, Any]):
    """The certifier of a design's gains (:func:`gain_certifier`) on the
    plant description it was made with: the tuner's ``values`` of the design, with the
    derivative filter the design chose (``loop.derivative_filter_tc``)."""
    loop = result.get("loop") or {}
    tf = float(loop.get("derivative_filter_tc", values["derivative_filter_tc"]))
    return gain_certifier(result["gains"], {**values, "derivative_filter_tc": tf})


@dataclass(frozen=True)
class Decision:
    """One decision of the schedule (:meth:`SelfTuner.decide`).

    Attributes
    ----------
    t : float
        The scheduled time [s]: the decision acts from the first sample at or after it.
    estimate : NetworkEstimate or None
        The estimate it was made on (None before the first sample).
    retune : RetuneDecision or None
        The policy's decision (None with ``adapt`` off).
    finding : GuardFinding or None
        The guard's finding (None while the networks agree).
    """

    t: float
    estimate: NetworkEstimate | None
    retune: RetuneDecision | None
    finding: GuardFinding | None

    @property
    def retunes(self) -> bool:
        """Design now for :attr:`network`."""
        return self.retune is not None and self.retune.retune

    @property
    def network(self) -> Network | None:
        """The estimated network a retune designs for (None without a retune)."""
        return self.retune.network if self.retunes else None

    def request_values(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """The design request of a retune: the tuner's values with the estimated N, C, Tp."""
        net = self.network
        return {**values, "N": float(net.N), "C": float(net.C), "Tp": float(net.Tp)}

    def why(self) -> str:
        """The request's reason, naming the estimated network (the result's ``why``)."""
        r = self.retune
        return f"adaptive retune ({r.reason}) for the estimated network {r.network}: {r.detail}"


class SelfTuner:
    """Estimator, policy, guard and their schedule (see the module docstring).

    Parameters
    ----------
    values : mapping
        The tuner's values (:data:`aqm_tuner.params.TUNER_PARAMS`, which hold the
        self-tuning parameters of :data:`aqm_tuner.adapt.ADAPT_PARAMS`).
    """

    def __init__(self, values: Mapping[str, Any]) -> None:
        self.values = dict(values)
        self.estimator = NetworkEstimator(EstimatorSettings.from_values(values))
        self.policy = RetunePolicy(RetuneSettings.from_values(values))
        self.guard = WrongNetworkGuard(GuardSettings.from_values(values),
                                       recheck=float(values["retune.recheck"]))
        self.period_ns = sec_to_ns(float(values["retune.period"]))
        self.next_ns = self.period_ns
        #: the network of the live gains (None before the first design)
        self.live: Network | None = None
        self.live_q0 = float(values["q0"])
        self.decisions = 0
        self.retunes = 0

    @property
    def adapt(self) -> bool:
        return bool(self.values["adapt"])

    @property
    def next_time(self) -> float:
        """The time of the next decision [s]."""
        return self.next_ns * 1e-9

    def reconfigure(self, values: Mapping[str, Any]) -> None:
        """New parameter values (validated): the policy's and the guard's settings change at
        once (their state is kept); new estimator settings start the estimate again."""
        old = self.values
        self.values = dict(values)
        self.policy.settings = RetuneSettings.from_values(values)
        self.guard.settings = GuardSettings.from_values(values)
        self.guard.recheck = float(values["retune.recheck"])
        est = EstimatorSettings.from_values(values)
        if est != self.estimator.settings:
            self.estimator = NetworkEstimator(est)
        if float(values["retune.period"]) != float(old["retune.period"]):
            self.period_ns = sec_to_ns(float(values["retune.period"]))
            last = self.next_ns - sec_to_ns(float(old["retune.period"]))
            self.next_ns = max(last + self.period_ns, self.period_ns)

    # ------------------------------------------------------------------ the estimate
    def observe(self, values: Mapping[str, Any]) -> NetworkEstimate:
        """One telemetry sample (its key/values): the estimate after it."""
        return self.estimator.update(NetworkObservation.from_telemetry(values))

    @property
    def estimate(self) -> NetworkEstimate | None:
        return self.estimator.last

    # ------------------------------------------------------------------ the schedule
    def due(self, t_ns: int) -> bool:
        """A decision is due before the sample at ``t_ns`` (the first at or after its time)."""
        return t_ns >= self.next_ns

    def decide(self, told: Network, q0: float | None = None, t_ns: int | None = None) -> Decision:
        """The decision due now, on the newest estimate; the schedule moves on past ``t_ns``
        (default: the decision's own time).

        With ``adapt`` the policy judges the estimate against the live design's network;
        the guard compares it with the network the tuner is told (adapt off) or with the
        live design's (adapt on).
        """
        t = self.next_ns * 1e-9
        until = self.next_ns if t_ns is None else max(int(t_ns), self.next_ns)
        while self.next_ns <= until:
            self.next_ns += self.period_ns
        self.decisions += 1
        est = self.estimator.last
        q0 = self.live_q0 if q0 is None else float(q0)
        if est is None:
            return Decision(t, None, None, None)
        design = self.live if self.live is not None else told
        # adapt off: the told network against the estimate, once its design is the live one
        # (until then the live gains are another network's, and their certificate says nothing
        # about the told one's)
        if self.adapt:
            finding = self.guard.check(est, design, q0)
        else:
            finding = self.guard.check(est, told, q0) if design == told else None
        retune = self.policy.decide(est, design, q0) if self.adapt else None
        if retune is not None and retune.retune:
            self.retunes += 1
        return Decision(t, est, retune, finding)

    # ------------------------------------------------------------------ the live design
    def designed(self, result: Mapping[str, Any], values: Mapping[str, Any]) -> None:
        """A design is live (``result``: ``DesignResult.to_dict()``; ``values``: the tuner's
        values it was made for): its network and its gains' certifier; a retune the policy
        asked for is finished."""
        certify = design_certifier(result, values)
        self.live = told_network(values)
        self.live_q0 = float(values["q0"])
        self.guard.set_certifier(certify)
        if self.policy.pending is not None:
            self.policy.finished(ok=True, certify=certify)
        else:
            self.policy.set_certifier(certify)

    def failed(self) -> None:
        """The retune the policy asked for failed: the live gains stay, so does their certifier."""
        if self.policy.pending is not None:
            self.policy.finished(ok=False)

    def summary(self) -> dict[str, Any]:
        """Counts for a report."""
        return {"decisions": self.decisions, "retunes": self.retunes,
                "certificate_checks": self.policy.certificate_checks + self.guard.certificate_checks,
                "next": self.next_time if math.isfinite(self.next_time) else None}
