"""The fluid model of N homogeneous TCP flows (Misra-Gong-Towsley, Hollot et al.).

Pure Python, no ROS::

    dW/dt = 1/R(t) - W(t) * W(t-R(t)) * p'(t-R(t)) / (2 R(t-R(t)))
    dq/dt = N W(t) / R(t) - C,      q held in [0, buffer]
    R(t)  = max(q(t)/C + Tp, R_MIN),  W held in [1, W_max]

with ``p'`` the congestion signal of :mod:`aqm_plant.router_queue`, formed from
``gain_scale * p`` (clamped to 1) where the router marks with ``p``: a plant whose
linearised gain is exactly ``gain_scale`` times the fluid model's at the same q0, W0
(the plant parameter ``fluid_gain_scale``, default 1: the paper's model; for testing a
calibration, docs/plant.md).  The
delayed product ``W p' / R`` is kept in one history ring (one entry per step)
and read at ``t - R(t)`` by linear interpolation; before ``t = 0`` the history
is the initial state.  Integration: Heun (explicit trapezoidal, second order),
in plain Python floats because numpy's per-call overhead would dominate for
scalars (about 1 us per step here).  Details in ``docs/plant.md``.
"""

from __future__ import annotations

from math import floor

from .router_queue import R_MIN, QueueModel, interpolate

__all__ = ["FluidModel"]

class FluidModel(QueueModel):
    """The fluid model of N homogeneous flows (see the module docstring).

    State: ``W`` [packets], ``q`` [packets]; ``run(n)`` integrates n steps.
    ``gain_scale`` (> 0): the flows react to ``min(gain_scale * p, 1)`` where the
    router marks with ``p`` (1: the paper's model).
    """

    def __init__(self, *, N: float, C: float, Tp: float, buffer: float, dt: float,
                 q_init: float = 0.0, W_init: float = 1.0, p_init: float = 0.0,
                 W_max: float = 1000.0, gain_scale: float = 1.0) -> None:
        if not gain_scale > 0.0:
            raise ValueError(f"gain_scale = {gain_scale!r} is out of range: must be > 0")
        self.gain_scale = float(gain_scale)
        self.W = float(W_init)
        #: packets the router marked so far: its p times what it admitted (the router marks
        #: with p; the flows react to :meth:`p_seen`)
        self.marks = 0.0
        self._h: list[float] = []
        super().__init__(N=N, C=C, Tp=Tp, buffer=buffer, dt=dt, q_init=q_init,
                         W_init=W_init, p_init=p_init, W_max=W_max)

    def _rings(self):
        return super()._rings() + [(self._h, self._h_initial())]

    def _h_initial(self) -> float:
        if self.k == 0:
            return self.W * self.p_seen() / self.R
        return self._h[(self.k - 1) % self._L]

    def p_seen(self) -> float:
        """The mark probability the flows react to: ``min(gain_scale * p, 1)`` (``p`` when
        ``gain_scale`` is 1, exactly)."""
        ps = self.gain_scale * self.p
        return ps if ps < 1.0 else 1.0

    def _pe_initial(self) -> float:
        return self.p_seen() if self.k == 0 else self._pe[(self.k - 1) % self._L]

    def p_effective(self) -> float:
        """The congestion signal sent now: ``p_s + (1 - p_s) * df`` with ``p_s`` = :meth:`p_seen`."""
        ps = self.p_seen()
        return ps + (1.0 - ps) * self.df

    def arrival_rate(self) -> float:
        """N W / R [packets/s]."""
        return self.N * self.W / self.R

    def mean_window(self) -> float:
        return self.W

    def telemetry(self) -> dict[str, float]:
        """The keys only the fluid model has: ``marks`` (cumulative)."""
        return {"marks": self.marks}

    def observe(self) -> tuple[float, float, float, float, float, float]:
        """``(q, W, R, p, p_applied, arrival_rate)``: the same values as the base class
        computes, with R (the :attr:`R` property) evaluated once."""
        q, W, p, ps = self.q, self.W, self.p, self.p_seen()
        R = q / self.C + self.Tp
        if R < R_MIN:
            R = R_MIN
        k = self.k
        p_applied = interpolate(self._pe, self._L, k, k - R / self.dt,
                                ps + (1.0 - ps) * self.df)
        return q, W, R, p, p_applied, self.N * W / R

    def run(self, n: int) -> None:
        """Integrate ``n`` steps of ``dt`` with the current p, N, C, Tp (Heun).

        The history reads (:func:`~aqm_plant.router_queue.interpolate`) and the
        queue step (:func:`~aqm_plant.router_queue.queue_step`) are written out in
        the loop: the same operations in the same order, without two function
        calls per step (``test_reference_trajectories.py`` holds the results to the
        bit).
        """
        if n <= 0:
            return
        h, pe_ring, y_ring, L = self._h, self._pe, self._yr, self._L
        dt = self.dt
        hdt = 0.5 * dt
        inv_dt = 1.0 / dt
        N, C, Tp = self.N, self.C, self.Tp
        invC = 1.0 / C
        B, W_max = self.buffer, self.W_max
        p = self.p_seen()        # what the flows react to (self.p when gain_scale = 1)
        omp = 1.0 - p
        W, q, k, df = self.W, self.q, self.k, self.df
        arrived, drops, y = self.arrived, self.drops, self._y
        arrived0, drops0 = arrived, drops
        qs = self.q_sum
        served = dt * C
        r_min, fl = R_MIN, floor
        kf = float(k)            # k as a float (exact): float-only arithmetic is faster
        for k in range(k, k + n):
            qs += q
            R = q * invC + Tp
            if R < r_min:
                R = r_min
            pe = p + omp * df if df else p
            hk = W * pe / R
            j = k % L
            h[j] = hk
            pe_ring[j] = pe
            y_ring[j] = y
            # stage 1 at t_k: the delayed product at t_k - R(t_k), between steps i and
            # i + 1 <= k (R > 0), both in the ring (which now holds steps k+1-L .. k)
            x = kf - R * inv_dt
            i = fl(x)
            a = h[i % L]
            d = a + (x - i) * (h[(i + 1) % L] - a)
            a1 = N * W / R
            dW1 = 1.0 / R - 0.5 * W * d
            W1 = W + dt * dW1
            if W1 < 1.0:
                W1 = 1.0
            elif W1 > W_max:
                W1 = W_max
            q1 = q + dt * (a1 - C)
            if q1 < 0.0:
                q1 = 0.0
            elif q1 > B:
                q1 = B
            # stage 2 at t_{k+1} with the predicted state (history up to step k); a
            # read past step k (R1 < dt) is clamped to step k
            R1 = q1 * invC + Tp
            if R1 < r_min:
                R1 = r_min
            kf += 1.0
            x = kf - R1 * inv_dt
            i = fl(x)
            if i >= k:
                d = hk
            else:
                a = h[i % L]
                d = a + (x - i) * (h[(i + 1) % L] - a)
            a2 = N * W1 / R1
            W = W + hdt * (dW1 + 1.0 / R1 - 0.5 * W1 * d)
            if W < 1.0:
                W = 1.0
            elif W > W_max:
                W = W_max
            # the queue held in [0, buffer] (queue_step)
            inflow = hdt * (a1 + a2)
            arrived += inflow
            y += inflow
            q = q + inflow - served
            if q < 0.0:
                q = 0.0
                df = 0.0
            elif q > B:
                drops += q - B
                y -= q - B
                df = (q - B) / inflow
                q = B
            else:
                df = 0.0
        self.W, self.q, self.k, self.df = W, q, k + 1, df
        self.arrived, self.drops, self._y = arrived, drops, y
        self.q_sum = qs
        # p is the router's, held over the call: its marks are p times what it admitted
        self.marks += self.p * ((arrived - arrived0) - (drops - drops0))
