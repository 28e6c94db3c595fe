"""The PID's discretisation, as a frequency response the tuner designs with.

The digital PID of :mod:`aqm_pid_controller.pid` computes, at sample k with the
actual interval ``T_k = t_k - t_{k-1}`` [s] and ``e_k = q_k - q_ref`` [packets]::

    u_P[k] = Kp * e_k
    u_I[k] = u_I[k-1] + Ki * T_k * e_k                          (backward Euler)
    u_D[k] = (Tf * u_D[k-1] + Kd * (y_k - y_{k-1})) / (Tf + T_k)  (filtered backward difference)

with ``y = q`` (derivative on measurement, the default) or ``y = e``; for a
constant reference both give the same loop.  ``Tf`` [s] is the derivative filter
time constant.  For a constant ``T`` these are, in ``z = exp(j w T)``::

    I(z) = T / (1 - z^-1)                    -> 1 / (j w)        as T -> 0
    D(z) = (1 - z^-1) / (Tf + T - Tf z^-1)   -> j w / (1 + j w Tf) as T -> 0

so the controller's frequency response is ``C = Kp + Ki * I + Kd * D``, linear in
the three gains, which is what the parameter-space method needs.  The
zero-order hold between samples adds (to first order, below the Nyquist
frequency) a delay of ``T / 2``: the tuner includes it as an extra loop delay.

Functions take ``omega`` [rad/s] as a scalar or numpy array and return complex
values of the same shape.  ``sample_period = 0`` gives the continuous PID.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["integral_response", "derivative_response", "pid_response", "hold_delay"]


def _check(sample_period: float, derivative_filter_tc: float = 0.0) -> None:
    # math.isfinite: a scalar check, called at every frequency response the tuner computes
    if not (math.isfinite(sample_period) and sample_period >= 0.0):
        raise ValueError(f"sample_period = {sample_period!r} s is out of range: must be >= 0")
    if not (math.isfinite(derivative_filter_tc) and derivative_filter_tc >= 0.0):
        raise ValueError(
            f"derivative_filter_tc = {derivative_filter_tc!r} s is out of range: must be >= 0")


def integral_response(omega, sample_period: float = 0.0):
    """Frequency response of the integral operator (gain Ki excluded) [s].

    ``T / (1 - exp(-j w T))``; ``1 / (j w)`` for ``sample_period = 0``.
    """
    _check(sample_period)
    w = np.asarray(omega, dtype=float)
    if sample_period == 0.0:
        return 1.0 / (1j * w)
    T = sample_period
    # -expm1 keeps full precision when w T is small
    return T / (-np.expm1(-1j * w * T))


def derivative_response(omega, sample_period: float = 0.0, derivative_filter_tc: float = 0.0):
    """Frequency response of the filtered derivative (gain Kd excluded) [1/s].

    ``(1 - z^-1) / (Tf + T - Tf z^-1)``; ``j w / (1 + j w Tf)`` for ``sample_period = 0``.
    """
    _check(sample_period, derivative_filter_tc)
    w = np.asarray(omega, dtype=float)
    Tf = derivative_filter_tc
    if sample_period == 0.0:
        return 1j * w / (1.0 + 1j * w * Tf)
    T = sample_period
    one_minus_zinv = -np.expm1(-1j * w * T)
    return one_minus_zinv / (T + Tf * one_minus_zinv)


def pid_response(omega, kp: float, ki: float, kd: float, sample_period: float = 0.0,
                 derivative_filter_tc: float = 0.0):
    """``C(j w) = Kp + Ki I(w) + Kd D(w)`` of the implemented PID [1/packet]."""
    return (kp + ki * integral_response(omega, sample_period)
            + kd * derivative_response(omega, sample_period, derivative_filter_tc))


def hold_delay(sample_period: float) -> float:
    """The zero-order hold's equivalent delay [s]: half a sample period."""
    _check(sample_period)
    return 0.5 * sample_period
