"""The design: stable region, global minimum of the cost over it, certificate.

:func:`design` runs, for one plant description (:class:`aqm_tuner.linear_model.LoopModel`:
the network, the loop and the calibration):

1. the r1 range with a stable cell (:func:`aqm_tuner.stability.r1_range`);
2. start points spread over the stable polygons of slices across the r1
   range, ranked by the cost on the base frequency grid (one broadcast evaluation;
   :mod:`aqm_tuner.starts`);
3. local minimax descent (:func:`aqm_tuner.minimax.minimise_psi`) from the best
   start points in distinct parts of the region, every accepted step guarded by
   the Nyquist count (a step can never leave the stable set); with a decay rate the
   descent also linearises the decay constraint (:mod:`aqm_tuner.decay_design`);
4. the certificate at the optimum (:func:`certify`): the rightmost
   characteristic roots (spectral collocation + Newton, :mod:`aqm_tuner.roots`),
   the Nyquist count, Psi with the frequency of its peak, gain/phase/delay margins,
   the noise gain; for a calibrated plant also the same gains on its fluid model.

The cost is the paper's Psi, plus the noise term of :mod:`aqm_tuner.noise` when a noise
level is given; with a derivative filter range the design chooses Tf in it
(:mod:`aqm_tuner.filter_search`).

Everything is a pure function of its arguments (safe to run in a worker
thread); nothing is cached between calls.  Results are small typed objects
(:mod:`aqm_tuner.results`), JSON-ready through their ``to_dict()``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from .cost import DEFAULT_W1, DEFAULT_W2, PsiEvaluator, Weights, weights as make_weights
from .decay import max_decay, shifted_counts
from .decay_design import (POLISH_MARGIN, NetworkDecay, check_decay, decay_start_points,
                           joint_constraints, other_networks, unreachable_decay_reason)
from .filter_search import check_filter_range, choose_filter
from .linear_model import LoopModel, NormalisedGains, loop_model
from .margins import Margins, margins as loop_margins
from .minimax import minimise_psi
from .noise import NOISE_WEIGHT, NoiseAwareEvaluator, NoiseTerm, check_noise
from .results import Certificate, DesignResult, Evaluation, NotStabilisable, SearchLog, StartRun
from .roots import QuasiPolynomial, rightmost_roots
from .stability import (StabilityGuard, decide_unstable, ideal_companion, ideal_slice,
                        nyquist_counts, r1_range)
from .starts import pick_distinct, slice_start_points, stable_best, start_points

__all__ = ["DesignResult", "Certificate", "Evaluation", "SearchLog", "StartRun", "NetworkDecay",
           "NotStabilisable", "design", "design_model", "evaluate", "certify",
           "slice_optimum", "min_psi_curve", "start_points", "pick_distinct", "point_box",
           "check_point", "POINT_BOX_FACTOR", "WARM_START_CHANGE"]


def design_model(N, C, Tp, q0, *, coefficients="derived", sample_period=0.0, latency=0.0,
                 derivative_filter_tc=0.0, gain_factor=1.0, extra_delay=0.0) -> LoopModel:
    """The validated plant description :class:`LoopModel` (ValueError naming a bad value).

    Parameters and errors as :func:`aqm_tuner.linear_model.loop_model`.
    """
    return loop_model(N, C, Tp, q0, coefficients=coefficients, sample_period=sample_period,
                      latency=latency, derivative_filter_tc=derivative_filter_tc,
                      gain_factor=gain_factor, extra_delay=extra_delay)


def _plant_of(plant, network, loop) -> LoopModel:
    """The plant description of a call: ``plant`` (validated again), or built from the
    network (N, C, Tp, q0) and the loop keywords (those not given take their defaults)."""
    given = {k: v for k, v in loop.items() if v is not None}
    if plant is None:
        if any(v is None for v in network):
            raise TypeError("the network N, C, Tp, q0 (or plant=, a LoopModel) is required")
        return loop_model(*network, **given)
    if not isinstance(plant, LoopModel):
        raise ValueError(f"plant = {plant!r} must be a LoopModel "
                         f"(aqm_tuner.linear_model.loop_model)")
    if any(v is not None for v in network) or given:
        raise ValueError("give either plant= (a LoopModel) or the network and loop keywords "
                         "(N, C, Tp, q0, " + ", ".join(loop) + "), not both")
    return loop_model(**plant.description())


#: how far beyond the scale of the stable set a point may be evaluated
POINT_BOX_FACTOR = 1000.0


def point_box(model: LoopModel) -> tuple[float, float, float]:
    """Bounds (|r0|, |r1|, |r2 - R0|) of the points :func:`evaluate` accepts.

    The scale of the stable set is S = 2 + b/h^2 + a/h (h = R0 + tau; the level
    curve's size at w = 1/h, where the stabilising r1 end), with r0 ~ S/h and
    r2 - R0 ~ S h; a point may be up to :data:`POINT_BOX_FACTOR` times that
    (further out every frequency grid grows with the gains).

    Returns
    -------
    (r0_max [1/s], r1_max, r2p_max [s]) : tuple of float
    """
    h = model.total_delay
    S = 2.0 + model.b / h ** 2 + model.a / h
    k = POINT_BOX_FACTOR
    return k * S / h, k * S, k * S * h


def check_point(model: LoopModel, r0: float, r1: float, r2: float) -> None:
    """Refuse a point outside :func:`point_box` or not finite.

    Parameters
    ----------
    model : LoopModel
    r0, r1, r2 : float

    Raises
    ------
    ValueError
        Naming the value and the allowed range.
    """
    m0, m1, m2 = point_box(model)
    R0 = model.op.R0
    for name, v, lo, hi in (("r0", r0, -m0, m0), ("r1", r1, -m1, m1),
                            ("r2", r2, R0 - m2, R0 + m2)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)):
            raise ValueError(f"{name} = {v!r} is not a finite number")
        if not lo <= v <= hi:
            raise ValueError(f"{name} = {v!r} is out of range: must be in [{lo:.6g}, {hi:.6g}] "
                             f"for this network ({POINT_BOX_FACTOR:g} times the size of its "
                             f"stable set)")


def _noise_term(model: LoopModel, noise_rms: float, noise_weight: float) -> NoiseTerm | None:
    """The noise term of a digital loop (its noise gain is reported even without noise)."""
    return NoiseTerm.of(model, noise_rms, noise_weight) if model.sample_period > 0 else None


def _evaluator(model: LoopModel, wts: Weights, gain_box, noise: NoiseTerm | None):
    """The cost's evaluator: Psi, plus the noise term when it is active."""
    ev = PsiEvaluator(model, wts, gain_box=gain_box)
    return NoiseAwareEvaluator(ev, noise) if noise is not None and noise.active else ev


def certify(model: LoopModel, x, evaluator=None, wts: Weights | None = None,
            decay: float = 0.0, noise_rms: float = 0.0,
            noise_weight: float = NOISE_WEIGHT) -> Certificate:
    """Stability certificate and performance at one point.

    Parameters
    ----------
    model : LoopModel
        The plant description.
    x : sequence of float
        (r0, r1, r2), normalised gains.
    evaluator : PsiEvaluator or NoiseAwareEvaluator, optional
        Reused if given (built from ``wts`` and the noise level otherwise).
    wts : Weights, optional
        Default: the paper's weights.
    decay : float
        A decay rate sigma [1/s] to certify as well (every root left of Re s = -sigma).
    noise_rms, noise_weight : float
        The noise level [packets rms] and weight of the cost's noise term (without an
        evaluator; a NoiseAwareEvaluator brings its own).

    Returns
    -------
    Certificate
        Psi (with its peak frequency and limit), the spectral abscissa and the
        rightmost roots (upper half plane) of the characteristic quasi-polynomial
        (for a digital loop: of its continuous surrogate, see
        :meth:`LoopModel.quasi_polynomial`), the Nyquist count of unstable roots,
        ``stable`` (both agree that there is none), the margins, and for a digital
        loop the noise gain and the noise term.
    """
    r0, r1, r2 = (float(v) for v in x)
    noise = evaluator.noise if isinstance(evaluator, NoiseAwareEvaluator) else None
    if isinstance(evaluator, NoiseAwareEvaluator):
        evaluator = evaluator.inner
    if evaluator is None:
        evaluator = PsiEvaluator(model, wts or make_weights(),
                                 gain_box=(abs(r0), abs(r1), abs(r2 - model.op.R0)))
    if noise is None:
        noise = _noise_term(model, noise_rms, noise_weight)
    R = evaluator.evaluate((r0, r1, r2))
    qp = QuasiPolynomial.from_terms(model.quasi_polynomial(r0, r1, r2))
    roots = rightmost_roots(qp, count=6)
    alpha = float(np.max(roots.real)) if roots.size else -math.inf
    z = int(nyquist_counts(model, np.array([[r0, r1, r2]]))[0])
    if decay > 0 or model.sample_period > 0:
        zd = int(shifted_counts(model, np.array([[r0, r1, r2]]), decay)[0])
    else:
        zd = z
    return Certificate(
        psi=R.psi, psi_peak_omega=R.omega, psi_limit=R.limit, spectral_abscissa=alpha,
        rightmost_roots=tuple(complex(v) for v in roots), unstable_roots=z,
        stable=bool(z == 0 and alpha < 0), margins=loop_margins(model, r0, r1, r2),
        decay=float(decay), decay_roots=zd, decay_met=bool(zd == 0 and alpha <= -decay),
        noise_gain=noise.gain((r0, r1, r2)) if noise is not None else math.nan,
        noise_rms=noise.noise_rms if noise is not None else 0.0,
        noise_term=noise.value((r0, r1, r2)) if noise is not None else 0.0)


def _screening_certificate(model: LoopModel, x, evaluator, noise: NoiseTerm | None) -> Certificate:
    """The cost and the Nyquist count at x, without the roots and the margins: what the
    filter search compares its designs by (the design chosen is certified in full)."""
    inner = evaluator.inner if isinstance(evaluator, NoiseAwareEvaluator) else evaluator
    R = inner.evaluate(x)
    z = int(nyquist_counts(model, np.array([x], dtype=float))[0])
    nan = math.nan
    return Certificate(
        psi=R.psi, psi_peak_omega=R.omega, psi_limit=R.limit, spectral_abscissa=nan,
        rightmost_roots=(), unstable_roots=z, stable=z == 0,
        margins=Margins(nan, nan, nan, nan, nan), decay_roots=z, decay_met=z == 0,
        noise_gain=noise.gain(x) if noise is not None else nan,
        noise_rms=noise.noise_rms if noise is not None else 0.0,
        noise_term=noise.value(x) if noise is not None else 0.0)


def _fluid_certificate(model: LoopModel, gains, wts: Weights, decay: float, noise_rms: float,
                       noise_weight: float) -> Certificate | None:
    """The same gains (Kp, Ki, Kd) certified on the fluid model of a calibrated plant
    (None when the plant is the fluid model)."""
    if not model.calibrated:
        return None
    fluid = model.fluid()
    x = fluid.normalised(gains.Kp, gains.Ki, gains.Kd).as_array()
    return certify(fluid, x, wts=wts, decay=decay, noise_rms=noise_rms, noise_weight=noise_weight)


#: iterations of one local descent: plain, and decay-constrained (near max_decay the set is a
#: thin neighbourhood of the max-decay PID, and the descent along it takes 120-140
#: iterations: sigma = 1.4 and 1.5 for the paper's network and the tuner's loop)
MAX_ITERATIONS = 80
MAX_ITERATIONS_DECAY = 300


def _max_iterations(sigma: float) -> int:
    return MAX_ITERATIONS if sigma == 0 else MAX_ITERATIONS_DECAY


#: the largest relative change of N, C, Tp or q0 for which a retune warm-starts (``previous``)
WARM_START_CHANGE = 0.25


def _same_settings(d, model: LoopModel, wts: Weights, sigma: float, noise_rms: float,
                   noise_weight: float, *, filter_tc: bool = True) -> bool:
    """Was the design ``d`` (a result's ``to_dict()``) made with this model's coefficients,
    loop (its filter too unless ``filter_tc`` is False), calibration, weights, decay rate and
    noise term?  (Results without calibration or noise keys are the fluid, noise-free ones.)"""
    def close(a, b) -> bool:
        return abs(float(a) - b) <= 1e-12 * (1 + abs(b))

    cal = d.get("calibration") or {}
    prev_noise = float(d.get("noise_rms", 0.0))
    return (d["coefficients"] == model.coefficients
            and all(close(d["loop"][k], v) for k, v in model.to_dict().items()
                    if k != "tau" and (filter_tc or k != "derivative_filter_tc"))
            and close(cal.get("gain_factor", 1.0), model.gain_factor)
            and close(cal.get("extra_delay", 0.0), model.extra_delay)
            and Weights(*(tuple(c) for pair in (d["weights"]["w1"], d["weights"]["w2"])
                          for c in pair)) == wts
            and close(d.get("decay", 0.0), sigma)
            and close(prev_noise, noise_rms)
            and (noise_rms == 0 or close(d.get("noise_weight", NOISE_WEIGHT), noise_weight)))


def _previous_gains(model: LoopModel, previous, same) -> np.ndarray | None:
    """The previous design's gains in this model's coordinates when ``same(d)`` holds and its
    network is within WARM_START_CHANGE of this one's, else None."""
    if previous is None:
        return None
    d = previous.to_dict() if hasattr(previous, "to_dict") else previous
    try:
        g, op = d["gains"], d["operating_point"]
        near = all(abs(float(op[k]) - v) <= WARM_START_CHANGE * abs(v)
                   for k, v in (("N", model.op.N), ("C", model.op.C), ("Tp", model.op.Tp),
                                ("q0", model.op.q0)))
        ok = near and same(d)
        kp, ki, kd = float(g["Kp"]), float(g["Ki"]), float(g["Kd"])
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    if not ok:
        return None
    x = model.normalised(kp, ki, kd).as_array()
    return x if np.all(np.isfinite(x)) else None


def _result(model: LoopModel, x, cert: Certificate, r1r, t0: float, wts: Weights, search,
            md, noise_weight: float, sigma: float = 0.0, elsewhere=(),
            fluid: bool = True) -> DesignResult:
    r = NormalisedGains.of(x)
    gains = model.gains(r)
    return DesignResult(
        operating_point=model.op, r=r, gains=gains, certificate=cert,
        r1_range=(float(r1r.low), float(r1r.high)),
        r1_intervals=tuple((float(a), float(b)) for a, b in r1r.intervals),
        seconds=time.perf_counter() - t0, coefficients=model.coefficients, loop=model.to_dict(),
        weights=wts, search=search, max_decay=md, decay_networks=tuple(elsewhere), plant=model,
        fluid=(_fluid_certificate(model, gains, wts, sigma, cert.noise_rms, noise_weight)
               if fluid else None),
        noise_weight=noise_weight)


def _descend_from(model: LoopModel, wts: Weights, sigma: float, noise: NoiseTerm | None,
                  noise_weight: float, x0: np.ndarray, r1r, t0: float, md,
                  screening: bool = False):
    """One certified local descent from x0 (a retune's warm start), or None if x0 is not
    stable (decay-feasible) for this model or the descent fails certification."""
    lo, hi = r1r.low, r1r.high
    if not (x0[0] > 0 and lo < x0[1] < hi):
        return None
    R0 = model.op.R0
    gain_box = (2.0 * abs(x0[0]) + 1.0, 2.0 * abs(x0[1]) + 1.0, 2.0 * abs(x0[2] - R0) + 1.0)
    guard = StabilityGuard(model, *gain_box)

    def accept(x):
        if not guard.stable(x):
            return False
        return sigma == 0 or shifted_counts(model, x, sigma)[0] == 0

    if not accept(x0):
        return None
    ev = _evaluator(model, wts, gain_box, noise)
    scale = np.array(gain_box) / 2.0
    res = minimise_psi(ev, x0, lower=(1e-12, lo, -np.inf), upper=(np.inf, hi, np.inf),
                       accept=accept, scale=scale, constraints=joint_constraints(model, sigma),
                       max_iterations=_max_iterations(sigma))
    if screening:
        cert = _screening_certificate(model, res.x, ev, noise)
    else:
        cert = certify(model, res.x, ev, decay=sigma,
                       noise_rms=0.0 if noise is None else noise.noise_rms,
                       noise_weight=noise_weight)
    if not (cert.stable and cert.decay_met and res.converged):
        return None
    run = StartRun(start=NormalisedGains.of(x0), start_psi_grid=float(ev.psi_grid(x0[None])[0]),
                   x=NormalisedGains.of(res.x), psi=res.psi.psi, iterations=res.iterations,
                   converged=res.converged)
    search = SearchLog(slices=len(r1r.slices), start_points=1, starts=(run,), warm_start=True)
    return _result(model, res.x, cert, r1r, t0, wts, search, md, noise_weight, sigma,
                   fluid=not screening)


def _stable_r1_range(model: LoopModel):
    r1r = r1_range(model)
    if not r1r.found:
        reasons = sorted({sl.reason for sl in r1r.slices.values() if sl.reason})
        raise NotStabilisable(
            f"no PID stabilises the loop for N = {model.op.N:g}, C = {model.op.C:g}, "
            f"Tp = {model.op.Tp:g}, q0 = {model.op.q0:g} (R0 = {model.op.R0:.4g} s, "
            f"tau = {model.tau:.4g} s): no r1 = K Kp in (-2, {max(r1r.slices):.4g}] has a "
            f"stable cell; " + "; ".join(reasons[:2]))
    return r1r


def _design_fixed(model: LoopModel, wts: Weights, sigma: float, noise_rms: float,
                  noise_weight: float, *, starts: int, t0: float, previous=None,
                  decay_networks=None, start=None, screening: bool = False) -> DesignResult:
    """The design for one plant description with its fixed derivative filter.

    ``start``: gains (r0, r1, r2) whose certified local descent is taken instead of the
    search when it succeeds (the filter search's neighbouring design); ``previous``: a
    retune's warm start (:func:`design`).  ``screening``: a design of the filter search,
    compared by its cost: the optimum's stability by the Nyquist count only, no roots,
    margins, max_decay or fluid certificate (sigma must be 0).
    """
    noise = _noise_term(model, noise_rms, noise_weight)
    r1r = _stable_r1_range(model)
    md = max_decay(model) if not screening else None
    if sigma > 0 and not sigma < md.sigma:
        raise NotStabilisable(unreachable_decay_reason(model, sigma, md))
    others = other_networks(model, sigma, decay_networks)
    lo, hi = r1r.low, r1r.high
    if start is None and not others:
        start = _previous_gains(model, previous, lambda d: _same_settings(
            d, model, wts, sigma, noise_rms, noise_weight))
    if start is not None:
        res = _descend_from(model, wts, sigma, noise, noise_weight, np.asarray(start, float), r1r,
                            t0, md, screening=screening)
        if res is not None:
            return res
    X = slice_start_points(model, lo, hi)
    if len(X) == 0:
        raise NotStabilisable(f"no stable start point found in the stable r1 range "
                              f"[{lo:.6g}, {hi:.6g}]")
    if sigma > 0:
        X = decay_start_points(X, md, others)
    R0 = model.op.R0
    gain_box = (float(np.max(np.abs(X[:, 0]))) * 1.5, float(np.max(np.abs(X[:, 1]))) * 1.2 + 1,
                float(np.max(np.abs(X[:, 2] - R0))) * 1.5)
    ev = _evaluator(model, wts, gain_box, noise)
    coarse = ev.psi_grid(X)

    def feasible_elsewhere(rows):
        ok = np.ones(len(rows), bool)
        for o in others:
            ok[ok] = o.feasible(rows[ok])
        return ok

    good = stable_best(model, X, coarse, sigma=sigma, also=feasible_elsewhere if others else None)
    if good.size == 0 and others:
        nets = ", ".join(f"(N = {o.net[0]:g}, C = {o.net[1]:g}, Tp = {o.net[2]:g})" for o in others)
        raise NotStabilisable(f"decay = {sigma:g} 1/s is out of reach on the design network and "
                              f"{nets} together: no start point places every root of all of them "
                              f"left of Re s = -{sigma:g}")
    if good.size == 0:
        raise NotStabilisable(f"no start point in the stable r1 range "
                              f"[{lo:.6g}, {hi:.6g}] passed the stability test")
    X, coarse = X[good], coarse[good]
    scale = np.maximum(np.ptp(X, axis=0), 1e-6)
    picks = pick_distinct(X, coarse, starts if sigma == 0 else max(starts, 5), scale,
                          min_dist=0.1)
    guard = StabilityGuard(model, *gain_box)

    def accept(x):
        if not guard.stable(x):
            return False
        return sigma == 0 or (shifted_counts(model, x, sigma)[0] == 0
                              and all(o.feasible(x)[0] for o in others))

    cons = joint_constraints(model, sigma, others)
    best = None
    runs = []
    for i in picks:
        join = None if best is None else (best.x, best.psi.psi)
        res = minimise_psi(ev, X[i], lower=(1e-12, lo, -np.inf), upper=(np.inf, hi, np.inf),
                           accept=accept, scale=scale, constraints=cons, join=join,
                           max_iterations=_max_iterations(sigma))
        runs.append(StartRun(start=NormalisedGains.of(X[i]), start_psi_grid=float(coarse[i]),
                             x=NormalisedGains.of(res.x), psi=res.psi.psi,
                             iterations=res.iterations, converged=res.converged,
                             joined=res.joined))
        if best is None or res.psi.psi < best.psi.psi:
            best = res
    polish = None
    if sigma > 0:
        # the descents keep the roots DECAY_MARGIN inside the line; the best one is polished
        # with the finer POLISH_MARGIN (issue 18, item 11)
        res = minimise_psi(ev, best.x, lower=(1e-12, lo, -np.inf), upper=(np.inf, hi, np.inf),
                           accept=accept, scale=scale,
                           constraints=joint_constraints(model, sigma, others, POLISH_MARGIN),
                           max_iterations=_max_iterations(sigma))
        polish = StartRun(start=NormalisedGains.of(best.x), start_psi_grid=best.psi.psi,
                          x=NormalisedGains.of(res.x), psi=res.psi.psi,
                          iterations=res.iterations, converged=res.converged)
        if res.psi.psi < best.psi.psi:
            best = res
    x = best.x
    cert = (_screening_certificate(model, x, ev, noise) if screening else
            certify(model, x, ev, decay=sigma, noise_rms=noise_rms, noise_weight=noise_weight))
    if not (cert.stable and cert.decay_met):
        raise NotStabilisable(  # the guard makes this unreachable unless the tests disagree
            f"the optimum at r = {x.tolist()} failed certification: Nyquist count "
            f"{cert.unstable_roots}, spectral abscissa {cert.spectral_abscissa:.3g}, "
            f"roots right of -decay {cert.decay_roots}")
    elsewhere = tuple(o.certify(x) for o in others)
    for nd in elsewhere:
        if not (nd.unstable_roots == 0 and nd.decay_roots == 0
                and nd.spectral_abscissa <= -sigma):
            raise NotStabilisable(
                f"the optimum at r = {x.tolist()} failed the decay certificate on N = "
                f"{nd.N:g}, C = {nd.C:g}, Tp = {nd.Tp:g}: spectral abscissa "
                f"{nd.spectral_abscissa:.3g}, roots right of -decay {nd.decay_roots}")
    search = SearchLog(slices=len(r1r.slices), start_points=int(len(X)), starts=tuple(runs),
                       polish=polish)
    return _result(model, x, cert, r1r, t0, wts, search, md, noise_weight, sigma, elsewhere,
                   fluid=not screening)


def _design_filter(model: LoopModel, wts: Weights, noise_rms: float, noise_weight: float,
                   tf_range, *, starts: int, t0: float, previous=None) -> DesignResult:
    """The design choosing the derivative filter Tf in ``tf_range`` (:mod:`aqm_tuner.filter_search`)."""
    prev = _previous_gains(model, previous, lambda d: (
        _same_settings(d, model, wts, 0.0, noise_rms, noise_weight, filter_tc=False)
        and list((d.get("derivative_filter") or {}).get("range") or ()) == list(tf_range)))
    prev_tf = None
    if prev is not None:
        d = previous.to_dict() if hasattr(previous, "to_dict") else previous
        prev_tf = float(d["loop"]["derivative_filter_tc"])

    def design_at(tf: float, start):
        m = model.with_derivative_filter(tf)
        x0 = prev if isinstance(start, str) else (None if start is None else start.r.as_array())
        try:
            return _design_fixed(m, wts, 0.0, noise_rms, noise_weight, starts=starts, t0=t0,
                                 start=x0, screening=True)
        except NotStabilisable:
            return None

    res, search = choose_filter(design_at, *tf_range, previous_tf=prev_tf)
    if res is None:
        raise NotStabilisable(f"no derivative filter time constant in [{tf_range[0]:g}, "
                              f"{tf_range[1]:g}] s gave a design")
    # the design chosen, certified in full on the filter chosen (the search compared costs)
    m = res.plant
    cert = certify(m, res.r.as_array(), wts=wts, noise_rms=noise_rms, noise_weight=noise_weight)
    if not cert.stable:
        raise NotStabilisable(  # the Nyquist count said stable: unreachable unless tests disagree
            f"the optimum at r = {res.r.as_array().tolist()} with Tf = "
            f"{m.derivative_filter_tc:g} s failed certification: Nyquist count "
            f"{cert.unstable_roots}, spectral abscissa {cert.spectral_abscissa:.3g}")
    return replace(res, certificate=cert, max_decay=max_decay(m), filter_search=search,
                   fluid=_fluid_certificate(m, res.gains, wts, 0.0, noise_rms, noise_weight),
                   seconds=time.perf_counter() - t0)


def design(N=None, C=None, Tp=None, q0=None, *, plant: LoopModel | None = None,
           coefficients: str | None = None, w1=DEFAULT_W1, w2=DEFAULT_W2,
           sample_period: float | None = None, latency: float | None = None,
           derivative_filter_tc: float | None = None, decay: float = 0.0,
           noise_rms: float = 0.0, noise_weight: float = NOISE_WEIGHT,
           derivative_filter_range=None, starts: int = 3, previous=None,
           decay_networks=None) -> DesignResult:
    """The PID gains minimising the cost over all stabilising gains, certified.

    The cost is the paper's mixed sensitivity Psi, plus the noise term
    noise_weight (sigma_p / p0)^2 when ``noise_rms`` > 0 (:mod:`aqm_tuner.noise`).

    Parameters
    ----------
    N, C, Tp, q0 : float
        The network: flows, capacity [packets/s], propagation delay [s], queue
        set point [packets].
    plant : LoopModel, optional
        The plant description instead of the network and the loop keywords
        (:func:`aqm_tuner.linear_model.loop_model`: also the calibration's gain factor
        and extra delay).
    coefficients : {"derived", "paper"}
        The plant's s^2 coefficient convention (default "derived").
    w1, w2 : pair of sequences
        Weights on S and T, ``((num...), (den...))`` in descending powers of s.
    sample_period : float
        Controller sample period [s]; 0 (default) is the continuous PID.
    latency : float
        Extra loop delay [s] (default 0).
    derivative_filter_tc : float
        Derivative filter time constant [s] (default 0); ignored with a
        ``derivative_filter_range``.
    decay : float
        Decay rate sigma [1/s]: minimise over the gains that place every
        characteristic root left of Re s = -sigma (0: over all stabilising
        gains).  Must be below the network's ``max_decay``.
    noise_rms : float
        rms of the queue samples' sample-to-sample jumps [packets, at the sample period]
        the cost prices (:mod:`aqm_tuner.noise`; 0: the paper's cost); needs a digital loop.
    noise_weight : float
        Weight of the noise term (default :data:`aqm_tuner.noise.NOISE_WEIGHT`).
    derivative_filter_range : (lo, hi) [s], optional
        The design chooses Tf in [lo, hi] (0 < lo < hi <= 10 s) minimising the cost, and
        certifies the filter chosen (its ``loop`` and ``plant`` carry it); None: the
        fixed ``derivative_filter_tc``.  Not with a decay rate.
    starts : int
        Local descents from the best distinct start points.
    previous : DesignResult or its ``to_dict()``, optional
        A retune's warm start: the current design.  When it was made with the
        same coefficients, loop, calibration, weights, decay and noise term (and the
        same filter range) for a network within :data:`WARM_START_CHANGE` (relative,
        each of N, C, Tp, q0) of this one, its gains (Kp, Ki, Kd), in this network's
        coordinates, are the start of one local descent instead of the search over the
        whole region (with a filter range: of the designs near its Tf); the r1 range and
        the certificate are computed again as always.  Otherwise (or when its gains do
        not stabilise this network) the full search runs.
    decay_networks : sequence of (N, C, Tp), optional
        More networks (same q0, loop and calibration) on which the same gains (Kp, Ki,
        Kd) must place every root left of Re s = -decay too: a decay rate that holds
        where the plant may really be, not only on the design network (the cost is
        still the design network's).  Needs decay > 0; certified on each (the
        result's ``decay_networks``); no warm start.

    Returns
    -------
    DesignResult
        Certified on the plant description (``certificate``) and, when it is
        calibrated, on its fluid model too (``fluid``).

    Raises
    ------
    ValueError
        For an invalid input, naming the value and its range.
    NotStabilisable
        When no PID stabilises the loop (or reaches the decay rate).
    """
    t0 = time.perf_counter()
    model = _plant_of(plant, (N, C, Tp, q0), {
        "coefficients": coefficients, "sample_period": sample_period, "latency": latency,
        "derivative_filter_tc": derivative_filter_tc})
    wts = make_weights(w1, w2)
    sigma = check_decay(decay)
    noise_rms, noise_weight = check_noise(model, noise_rms, noise_weight)
    tf_range = check_filter_range(derivative_filter_range)
    if tf_range is None:
        return _design_fixed(model, wts, sigma, noise_rms, noise_weight, starts=starts, t0=t0,
                             previous=previous, decay_networks=decay_networks)
    if sigma > 0 or decay_networks:
        raise ValueError(f"derivative_filter_range = {derivative_filter_range!r} with a decay rate "
                         f"is not supported: give a fixed derivative_filter_tc with decay > 0, "
                         f"or decay = 0 to let the design choose the filter")
    return _design_filter(model, wts, noise_rms, noise_weight, tf_range, starts=starts, t0=t0,
                          previous=previous)


def evaluate(r0, r1, r2, N=None, C=None, Tp=None, q0=None, *, plant: LoopModel | None = None,
             coefficients: str | None = None, w1=DEFAULT_W1, w2=DEFAULT_W2,
             sample_period: float | None = None, latency: float | None = None,
             derivative_filter_tc: float | None = None, decay: float = 0.0,
             noise_rms: float = 0.0, noise_weight: float = NOISE_WEIGHT) -> Evaluation:
    """Psi (and the cost), stability certificate, margins and gains at one point.

    Parameters
    ----------
    r0, r1, r2 : float
        Normalised gains on the plant (r = K (Ki, Kp), K Kd + R0 with its gain K),
        inside :func:`point_box`.
    N, C, Tp, q0, plant, coefficients, w1, w2, sample_period, latency, derivative_filter_tc
        As :func:`design`.
    decay : float
        A decay rate [1/s] to certify too (the certificate's ``decay_met``).
    noise_rms, noise_weight : float
        The cost's noise term, as :func:`design`.

    Returns
    -------
    Evaluation
        With the same gains on the fluid model (``fluid``) when the plant is calibrated.

    Raises
    ------
    ValueError
        For an invalid input, naming the value and its range.
    """
    model = _plant_of(plant, (N, C, Tp, q0), {
        "coefficients": coefficients, "sample_period": sample_period, "latency": latency,
        "derivative_filter_tc": derivative_filter_tc})
    check_point(model, r0, r1, r2)
    wts = make_weights(w1, w2)
    sigma = check_decay(decay)
    noise_rms, noise_weight = check_noise(model, noise_rms, noise_weight)
    r = NormalisedGains.of((r0, r1, r2))
    cert = certify(model, (r0, r1, r2), wts=wts, decay=sigma, noise_rms=noise_rms,
                   noise_weight=noise_weight)
    gains = model.gains(r)
    return Evaluation(r=r, gains=gains, operating_point=model.op, certificate=cert,
                      coefficients=model.coefficients, loop=model.to_dict(), weights=wts,
                      plant=model, noise_weight=noise_weight,
                      fluid=_fluid_certificate(model, gains, wts, sigma, noise_rms, noise_weight))


def slice_optimum(model: LoopModel, r1: float, evaluator: PsiEvaluator, cells=None):
    """min Psi over the stable cells of one slice.

    Parameters
    ----------
    model : LoopModel
        The loop whose stability (:func:`aqm_tuner.stability.decide_unstable`)
        each start point must have.
    r1 : float
        The slice r1 = K Kp.
    evaluator : PsiEvaluator
    cells : list of ndarray, optional
        The slice's cells ([r2, r0] vertices); default the ideal (companion's)
        polygon, whose start points are then checked with the true loop.

    Returns
    -------
    (x, psi) : (ndarray of (r0, r1, r2), float), or (None, inf) without a stable cell.
    """
    if cells is None:
        scout = model if model.ideal else ideal_companion(model)
        cells = ideal_slice(scout, r1).cells
    if not cells:
        return None, math.inf
    X = start_points({float(r1): cells})
    coarse = evaluator.psi_grid(X)
    good = stable_best(model, X, coarse, want=8)
    if good.size == 0:
        return None, math.inf
    X, coarse = X[good], coarse[good]

    def accept(x):
        return decide_unstable(model, x[None, :])[0] == 0

    best = None
    for i in pick_distinct(X, coarse, 2, np.maximum(np.ptp(X, axis=0), 1e-6), min_dist=0.1):
        res = minimise_psi(evaluator, X[i], free=(True, False, True), lower=(1e-12, -2, -np.inf),
                           accept=accept)
        if best is None or res.psi.psi < best.psi.psi:
            best = res
    return best.x, best.psi.psi


def min_psi_curve(model: LoopModel, r1_values, wts: Weights | None = None):
    """min over (r0, r2) of Psi for each r1 (the paper's "Psi versus r1" figure).

    Parameters
    ----------
    model : LoopModel
    r1_values : array_like
    wts : Weights, optional

    Returns
    -------
    (r1, psi, x) : ndarrays
        The r1 values, the minimum Psi of each slice (inf where no stable
        cell) and the slice optima (n, 3).
    """
    wts = wts or make_weights()
    r1_values = np.asarray(r1_values, dtype=float)
    scout = model if model.ideal else ideal_companion(model)
    slices = [ideal_slice(scout, float(r1)) for r1 in r1_values]
    pts = np.vstack([c for sl in slices for c in sl.cells]) if any(sl.cells for sl in slices) \
        else np.zeros((1, 2))
    R0 = model.op.R0
    ev = PsiEvaluator(model, wts, gain_box=(1.5 * float(np.max(pts[:, 1])) + 1,
                                            float(np.max(np.abs(r1_values))) + 1,
                                            1.5 * float(np.max(np.abs(pts[:, 0] - R0))) + 1))
    psis = np.full(len(r1_values), math.inf)
    xs = np.full((len(r1_values), 3), np.nan)
    for k, (r1, sl) in enumerate(zip(r1_values, slices)):
        x, p = slice_optimum(model, float(r1), ev, sl.cells)
        if x is not None:
            psis[k], xs[k] = p, x
    return r1_values, psis, xs
