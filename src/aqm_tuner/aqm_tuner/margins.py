"""Classical stability margins of the loop L(jw) = P(jw) exp(-j w tau) C(jw).

* gain margin: the factor k > 1 by which the loop gain can grow before the
  Nyquist curve reaches -1: min over phase crossovers (Im L = 0, Re L < 0,
  |L| < 1) of 1/|L|; ``gain_margin_lower`` the factor k < 1 likewise from the
  crossovers with |L| > 1 (inf / 0 when there is none);
* phase margin [deg]: min over gain crossovers (|L| = 1) of 180 + angle(L),
  wrapped to (-180, 180];
* delay margin [s]: the smallest extra loop delay that makes the loop
  unstable, min over gain crossovers w_c of ((angle L(jw_c) + pi) mod 2 pi) / w_c.

For a digital loop the search is the band up to pi/T.  Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aqm_common.jsonutil import to_jsonable

from .freq import FrequencyData, frequency_grid, loop_gain_bound, loop_gain_bound_end
from .linear_model import LoopModel
from .numerics import refine_roots

__all__ = ["Margins", "margins"]


@dataclass(frozen=True)
class Margins:
    """Gain, phase and delay margins of a loop, with the crossover frequencies.

    Attributes
    ----------
    gain_margin : float
        Factor (> 1) by which the loop gain can grow before instability; inf
        when no phase crossover with |L| < 1 exists.
    gain_margin_db : float
        The same in dB (20 log10).
    gain_margin_lower : float
        Factor (< 1) by which the loop gain can shrink before instability (a
        phase crossover with |L| > 1); 0 when there is none.
    phase_margin : float
        [deg], min over the gain crossovers of 180 + angle L, in (-180, 180].
    delay_margin : float
        [s], the smallest extra loop delay that destabilises the loop.
    gain_crossover : tuple of float
        Frequencies with |L| = 1 [rad/s].
    phase_crossover : tuple of float
        The phase crossover that sets ``gain_margin`` [rad/s] (empty if none).
    """

    gain_margin: float
    gain_margin_db: float
    gain_margin_lower: float
    phase_margin: float
    delay_margin: float
    gain_crossover: tuple = field(default_factory=tuple)
    phase_crossover: tuple = field(default_factory=tuple)

    def to_dict(self) -> dict:
        """JSON-ready dict (:mod:`aqm_common.jsonutil`: infinities as "inf")."""
        return to_jsonable({
            "gain_margin": self.gain_margin, "gain_margin_db": self.gain_margin_db,
            "gain_margin_lower": self.gain_margin_lower, "phase_margin": self.phase_margin,
            "delay_margin": self.delay_margin, "gain_crossover": list(self.gain_crossover),
            "phase_crossover": list(self.phase_crossover)})


def _crossings(fun, w, v):
    s = np.signbit(v)
    k = np.nonzero(s[1:] != s[:-1])[0]
    if k.size == 0:
        return np.zeros(0)
    return refine_roots(fun, w[k], w[k + 1], v[k], v[k + 1])


def margins(model: LoopModel, r0: float, r1: float, r2: float) -> Margins:
    """Gain, phase and delay margins of the loop at the normalised gains (r0, r1, r2).

    Parameters
    ----------
    model : LoopModel
        The linearised plant and the loop (:func:`aqm_tuner.linear_model.loop_model`).
    r0, r1, r2 : float
        Normalised gains r0 = K Ki, r1 = K Kp, r2 = K Kd + R0 (dimensionless).

    Returns
    -------
    Margins
        Margins and crossover frequencies [rad/s].
    """
    R0 = model.op.R0
    x = (r0, r1, r2)
    band_end = model.omega_nyquist
    digital = model.sample_period > 0
    # every gain crossover lies where the loop-gain bound is >= 1
    wt = np.geomspace(0.01 / model.total_delay, min(1e6 / model.total_delay, band_end), 3000)
    top = loop_gain_bound_end(model, wt, abs(r0), abs(r1), abs(r2 - R0), 1.0)
    w = frequency_grid(model, top, per_period=64, n_log=120)
    fd = FrequencyData.on(model, w)
    L = fd.loops(np.array([x]))[0]

    def Lof(om):
        return model.loop(om, *x)

    # gain crossovers: |L| = 1
    wc = _crossings(lambda om: np.abs(Lof(om)) - 1.0, w, np.abs(L) - 1.0)
    pm, dm = math.inf, math.inf
    if wc.size:
        ang = np.angle(Lof(wc))
        pm_i = np.degrees(np.angle(-np.exp(1j * ang)))        # 180 + angle, wrapped
        pm = float(np.min(pm_i))
        dm = float(np.min(np.mod(ang + np.pi, 2 * np.pi) / wc))
    # phase crossovers: Im L = 0 with Re L < 0; beyond the grid |L| is small (GM >> 1),
    # so extend until the loop-gain bound is below 1/GM
    gm_hi, gm_lo, wpc = math.inf, 0.0, []
    lo_w = w
    Lw = L
    for _ in range(12 if digital else 6):
        wp = _crossings(lambda om: Lof(om).imag, lo_w, Lw.imag)
        if wp.size:
            Lp = Lof(wp)
            neg = Lp.real < 0
            for om, val in zip(wp[neg], Lp[neg]):
                mag = abs(val)
                if mag < 1 and 1 / mag < gm_hi:
                    gm_hi = 1 / mag
                    wpc.append(float(om))
                elif mag > 1 and 1 / mag > gm_lo:
                    gm_lo = 1 / mag
        start = lo_w[-1]
        if start >= band_end * (1 - 1e-12):
            break
        if loop_gain_bound(model, start, abs(r0), abs(r1), abs(r2 - R0)) < 1.0 / gm_hi:
            break
        lo_w = frequency_grid(model, min(4 * start, band_end), per_period=64, n_log=2,
                              omega_low=start)
        if digital and lo_w[-1] < min(4 * start, band_end):
            lo_w = np.append(lo_w, min(4 * start, band_end))
        Lw = Lof(lo_w)
    gm_hi, gm_lo = float(gm_hi), float(gm_lo)
    return Margins(
        gain_margin=gm_hi,
        gain_margin_db=20 * math.log10(gm_hi) if math.isfinite(gm_hi) else math.inf,
        gain_margin_lower=gm_lo, phase_margin=pm, delay_margin=dm,
        gain_crossover=tuple(float(v) for v in wc),
        phase_crossover=tuple(wpc[-1:]))
