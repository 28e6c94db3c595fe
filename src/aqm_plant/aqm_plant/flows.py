"""N individual TCP flows sharing the router queue: the per-flow stochastic model.

Pure numpy, no ROS.  Flow i has its own ``Tp_i`` and ``W_i``; ``R_i = q/C +
Tp_i``; ``W_i`` grows by ``dt/R_i`` per step and halves on each mark; marks are
the events of a Poisson process of rate ``x_i(t - R_i) p'(t - R_i)`` with
``x_i = W_i / R_i`` (the stochastic process the fluid model averages).  They
are generated at send time: each flow accumulates the hazard ``x_i p' dt`` of
what it sends and draws a mark when that crosses an Exp(1) threshold; the mark
reaches the flow ``round(R_i / dt)`` steps later (``R_i`` at send time).
Details in ``docs/plant.md``.
"""

from __future__ import annotations

import math

import numpy as np

from .router_queue import R_MIN, QueueModel, queue_step

__all__ = ["FlowModel", "MAX_FLOWS", "MAX_MARKS_IN_FLIGHT"]

#: the most flows the per-flow model simulates (about 60 bytes of state each)
MAX_FLOWS = 1_000_000
#: the most marks in flight the per-flow model may have to keep, N * W_max (a flow has at
#: most about a window of marked packets in flight; 8 bytes each)
MAX_MARKS_IN_FLIGHT = 10_000_000

class FlowModel(QueueModel):
    """N individual TCP flows sharing the router queue (see the module docstring).

    ``N`` is rounded to the nearest integer (at least 1).  Flow i's propagation
    delay is ``Tp + Tp_spread * (u_i - 1/2)`` (at least 0) with ``u_i`` evenly
    spread in (0, 1) for the initial flows.  A run-time increase of N adds flows
    with the current mean window and a uniform random ``u``; a decrease removes
    the most recently added flows (their marks in flight are discarded).
    ``rng`` is a ``numpy.random.Generator``: runs with the same generator state
    are identical.
    """

    def __init__(self, *, N: float, C: float, Tp: float, buffer: float, dt: float,
                 q_init: float = 0.0, W_init: float = 1.0, p_init: float = 0.0,
                 W_max: float = 1000.0, Tp_spread: float = 0.0,
                 rng: np.random.Generator | None = None) -> None:
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.Tp_spread = float(Tp_spread)
        n = self._checked_count(N)
        self.W = np.full(n, float(W_init))
        self.u = (np.arange(n) + 0.5) / n
        self.E = self.rng.standard_exponential(n)  # hazard left until the next mark
        self.marks = 0
        self._pending: dict[int, list[np.ndarray]] = {}
        self._tmp = np.empty(n)
        super().__init__(N=N, C=C, Tp=Tp, buffer=buffer, dt=dt, q_init=q_init,
                         W_init=W_init, p_init=p_init, W_max=W_max)
        self._update_tp()

    @staticmethod
    def flow_count(N: float) -> int:
        """The number of flows the per-flow model simulates for a (real) N."""
        return max(1, int(round(N)))

    @property
    def marks_per_step(self) -> int:
        """The most marks one flow generates in one step (bounds the work and the marks
        in flight): after ``ceil(log2(W_max))`` halvings a window is at its floor 1, so
        one more (for safety) and any further mark from the same step change nothing but
        the ``marks`` count."""
        return max(1, math.ceil(math.log2(self.W_max))) + 1

    @classmethod
    def _checked_count(cls, N: float) -> int:
        if not N < MAX_FLOWS + 0.5:
            raise ValueError(f"N = {N!r} flows: the per-flow model simulates at most {MAX_FLOWS}")
        return cls.flow_count(N)

    def history_steps(self, C: float, Tp: float) -> float:
        """The longest round trip in dt steps: the flow with the largest ``Tp_i``."""
        return (self.buffer / C + Tp + self.Tp_spread / 2.0) / self.dt

    @property
    def n(self) -> int:
        """The number of flows now."""
        return self.W.size

    def _update_tp(self) -> None:
        self.Tp_i = np.maximum(self.Tp + self.Tp_spread * (self.u - 0.5), 0.0)
        self._clip_R = bool(self.Tp_i.min() < R_MIN)

    def set_network(self, N=None, C=None, Tp=None) -> None:
        n = None if N is None else self._checked_count(N)
        super().set_network(N=N, C=C, Tp=Tp)
        if n is not None:
            self._resize(n)
        self._update_tp()

    def _resize(self, n_new: int) -> None:
        n = self.n
        if n_new > n:
            extra = n_new - n
            self.W = np.concatenate([self.W, np.full(extra, float(self.W.mean()))])
            self.u = np.concatenate([self.u, self.rng.random(extra)])
            self.E = np.concatenate([self.E, self.rng.standard_exponential(extra)])
        elif n_new < n:
            self.W, self.u, self.E = self.W[:n_new], self.u[:n_new], self.E[:n_new]
            for step, lists in self._pending.items():
                self._pending[step] = [idx[idx < n_new] for idx in lists]
        self._tmp = np.empty(n_new)

    def arrival_rate(self) -> float:
        """Sum of W_i / R_i [packets/s]."""
        R = self.q / self.C + self.Tp_i
        if self._clip_R:
            R = np.maximum(R, R_MIN)
        return float(np.sum(self.W / R))

    def mean_window(self) -> float:
        return float(self.W.mean())

    def telemetry(self) -> dict[str, float]:
        """The keys only the per-flow model has."""
        return {"marks": float(self.marks)}

    def run(self, n: int) -> None:
        """Advance ``n`` steps of ``dt`` (explicit Euler for q and the windows)."""
        if n <= 0:
            return
        W, E, Tp_i, tmp = self.W, self.E, self.Tp_i, self._tmp
        pe_ring, L = self._pe, self._L
        pending = self._pending
        rng = self.rng
        dt, inv_dt = self.dt, 1.0 / self.dt
        C, B, W_max = self.C, self.buffer, self.W_max
        invC = 1.0 / C
        clip_R = self._clip_R
        cap = self.marks_per_step
        p = self.p
        q, k, df = self.q, self.k, self.df
        arrived, drops, marks = self.arrived, self.drops, self.marks
        served = dt * C
        for _ in range(n):
            # marks sent earlier that reach their flows now
            due = pending.pop(k, None)
            if due is not None:
                idx = due[0] if len(due) == 1 else np.concatenate(due)
                if idx.size:
                    if idx.size == 1 or np.unique(idx).size == idx.size:
                        W[idx] *= 0.5
                    else:  # a flow with two marks arriving in the same step
                        np.multiply.at(W, idx, 0.5)
                    np.maximum(W, 1.0, out=W)
                    marks += idx.size
            pe = p + (1.0 - p) * df if df else p
            pe_ring[k % L] = pe
            R = q * invC + Tp_i
            if clip_R:
                np.maximum(R, R_MIN, out=R)
            np.divide(W, R, out=tmp)           # x_i = W_i / R_i
            a = float(tmp.sum())
            if pe > 0.0:
                tmp *= pe * dt                 # hazard of what is sent in this step
                E -= tmp
                rounds = 0
                while E.min() <= 0.0:          # again: more than one mark in one step
                    idx = np.flatnonzero(E <= 0.0)
                    if rounds == cap:
                        # more marks from this step would only hold W at 1 when they
                        # arrive: not generated (the hazard left restarts at Exp(1))
                        E[idx] = rng.standard_exponential(idx.size)
                        break
                    delay = np.rint(R[idx] * inv_dt).astype(np.intp)
                    np.maximum(delay, 1, out=delay)
                    for d in np.unique(delay):
                        pending.setdefault(k + int(d), []).append(idx[delay == d])
                    E[idx] += rng.standard_exponential(idx.size)
                    rounds += 1
            np.divide(dt, R, out=R)            # additive increase dt / R_i
            W += R
            np.minimum(W, W_max, out=W)
            inflow = a * dt
            arrived += inflow
            q, dropped, df = queue_step(q, inflow, served, B)
            drops += dropped
            k += 1
        self.q, self.k, self.df = q, k, df
        self.arrived, self.drops, self.marks = arrived, drops, marks
