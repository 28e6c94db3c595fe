"""What the fluid and the per-flow model share: the router queue, the network, p and its history.

Pure Python, no ROS.  A model advances a fixed step ``dt`` [s] at a time with
the network (``N``, ``C`` [packets/s], ``Tp`` [s]) and the mark probability
``p`` held constant during a call of :meth:`QueueModel.run`; change them
between calls (they take effect on the next step).

What :class:`~aqm_plant.simulator.PlantSimulator` uses of a model (the
interface a new model provides, most simply by subclassing
:class:`QueueModel`): the attributes ``k`` (dt steps done), ``q``, ``p``
(read and written), ``marking`` (read and written: the controller's marking
code, which a model that marks packet by packet applies), ``N``, ``C``, ``Tp``,
``arrived``, ``drops``
(cumulative [packets]); the methods ``run(n)``, ``set_network(N=, C=, Tp=)``
(raising ``ValueError`` and changing nothing if refused), ``observe()`` (see
:meth:`QueueModel.observe`), ``departure_rate()``, ``head_sojourn()`` (the
time the fluid leaving now entered the queue: :meth:`QueueModel.head_sojourn`) and
``served()`` (packets transmitted so far); for the online estimator (issue 17) also
``q_sum`` (the queue summed over the steps: its time average is a difference over the
steps of a period), ``flows_open(window)`` and ``propagation_delay()``.  The queue is held in
[0, buffer]; what would exceed the buffer is dropped and counted, and the
dropped fraction ``f`` of the arrivals joins the congestion signal:
``p' = p + (1 - p) f`` (a dropped packet tells its flow about congestion as a
mark does).  The mathematics and the choices made where the paper is
silent are in ``docs/plant.md``.
"""

from __future__ import annotations

import math
from bisect import bisect_left

__all__ = ["R_MIN", "MAX_HISTORY_STEPS", "QueueModel", "queue_step", "interpolate"]

#: lower bound of the round-trip time [s] (Tp = 0 with an empty queue would give R = 0)
R_MIN = 1e-3
#: the longest round trip the delay histories hold, in dt steps (each ring has at most
#: 2 * (MAX_HISTORY_STEPS + 3) entries; see :meth:`QueueModel.history_steps`)
MAX_HISTORY_STEPS = 1_000_000


def queue_step(q: float, inflow: float, served: float, buffer: float) -> tuple[float, float, float]:
    """One step of the queue held in [0, buffer]: ``(q, dropped, drop fraction)``.

    ``inflow`` and ``served`` are the packets that arrived and that the link
    could send during the step; what would exceed ``buffer`` is dropped.
    """
    q = q + inflow - served
    if q < 0.0:
        return 0.0, 0.0, 0.0
    if q > buffer:
        return buffer, q - buffer, (q - buffer) / inflow
    return q, 0.0, 0.0


def interpolate(ring: list[float], L: int, k: int, x: float, latest: float) -> float:
    """A history ring read at step position ``x`` (fractional), linearly interpolated.

    The ring holds the values of steps ``k - L .. k - 1`` at index ``step % L``;
    ``latest`` is the value at step ``k`` (also used for any ``x >= k``).
    """
    i = math.floor(x)
    if i >= k:
        return latest
    a = ring[i % L]
    b = latest if i + 1 >= k else ring[(i + 1) % L]
    return a + (x - i) * (b - a)


class QueueModel:
    """What both models share: the queue, its counters, the network, p and p's history.

    ``k`` counts dt steps (time ``k * dt``).  ``arrived`` and ``drops`` are
    cumulative packet counts; ``p`` is the mark probability the router applies
    now, ``df`` the fraction of arrivals dropped in the last step.
    """

    def __init__(self, *, N: float, C: float, Tp: float, buffer: float, dt: float,
                 q_init: float = 0.0, W_init: float = 1.0, p_init: float = 0.0,
                 W_max: float = 1000.0) -> None:
        self.dt = float(dt)
        self.buffer = float(buffer)
        self.W_max = float(W_max)
        self.N, self.C, self.Tp = float(N), float(C), float(Tp)
        self.q = float(q_init)
        self.p = float(p_init)
        #: the controller's marking code (docs/controller.md); the fluid model marks with p
        #: whatever it is, the per-flow model's router spaces its marks by it
        self.marking = 0.0
        self.k = 0
        self.arrived = 0.0
        self.drops = 0.0
        self.df = 0.0
        #: the queue at the start of each step, summed over the steps [packet steps]
        self.q_sum = 0.0
        self._check_history(self.history_steps(self.C, self.Tp))
        #: packets that have entered the queue so far (admitted: arrived and not dropped), the
        #: q_init packets counted as entering at t = 0; the models keep it step by step
        self._q_init = self.q
        self._y = self.q
        # history of the effective mark probability p' (for p_applied) and of _y (for
        # head_sojourn); the fluid model adds its own ring of W p'/R with the same length
        self._L = 0
        self._pe: list[float] = []
        self._yr: list[float] = []
        self._ensure_history()

    # -- the network -------------------------------------------------------------
    def set_network(self, N: float | None = None, C: float | None = None,
                    Tp: float | None = None) -> None:
        """New N, C, Tp, effective from the next step (values already validated).

        Raises :class:`ValueError` (nothing changed) if the longest round trip
        would not fit in :data:`MAX_HISTORY_STEPS` steps.
        """
        C_new = self.C if C is None else float(C)
        Tp_new = self.Tp if Tp is None else float(Tp)
        self._check_history(self.history_steps(C_new, Tp_new))
        if N is not None:
            self.N = float(N)
        self.C, self.Tp = C_new, Tp_new
        self._ensure_history()

    @property
    def R(self) -> float:
        """Round-trip time now [s]: ``max(q/C + Tp, R_MIN)``."""
        return max(self.q / self.C + self.Tp, R_MIN)

    # -- history rings -------------------------------------------------------------
    def _rings(self) -> list[tuple[list[float], float]]:
        """The history rings and the value each holds before t = 0."""
        return [(self._pe, self._pe_initial()), (self._yr, self._q_init)]

    def _pe_initial(self) -> float:
        return self.p if self.k == 0 else self._pe[(self.k - 1) % self._L]

    def history_steps(self, C: float, Tp: float) -> float:
        """The longest round trip with capacity C and delay Tp, in dt steps (a float).

        q <= buffer, so R <= buffer/C + Tp (the per-flow model adds the largest
        ``Tp_i - Tp``).
        """
        return (self.buffer / C + Tp) / self.dt

    def _check_history(self, steps: float) -> None:
        if not steps <= MAX_HISTORY_STEPS:
            raise ValueError(
                f"the longest round trip, {steps * self.dt:.6g} s, is {steps:.6g} dt steps: more "
                f"than the {MAX_HISTORY_STEPS} steps of delay history a model keeps")

    def _ensure_history(self) -> None:
        """Make the rings long enough for the largest possible delay.

        q <= buffer, so R <= buffer/C + Tp until the network changes again.  The
        rings are sized for twice that; when a change needs more, they grow, and
        the part of the past that was never kept is taken as the oldest value kept.
        """
        r_max = self.buffer / self.C + self.Tp
        need = int(math.ceil(r_max / self.dt)) + 3
        if need <= self._L:
            return
        L_new = 2 * need
        if self._L == 0:
            for ring, v0 in self._rings():
                ring[:] = [v0] * L_new
            self._L = L_new
            return
        L, k = self._L, self.k
        for ring, _ in self._rings():
            old = list(ring)
            oldest = old[(k - L) % L]       # entries k-L .. k-1 are kept
            ring[:] = [oldest] * L_new
            for j in range(k - L, k):
                ring[j % L_new] = old[j % L]
        self._L = L_new

    def _lookup(self, ring: list[float], back_steps: float, latest: float) -> float:
        """Value of a ring at ``(k - back_steps) * dt``, linearly interpolated.

        ``latest`` is the value at step k (not yet in the ring).
        """
        return interpolate(ring, self._L, self.k, self.k - back_steps, latest)

    def p_effective(self) -> float:
        """The congestion signal sent now: ``p + (1 - p) * df``."""
        return self.p + (1.0 - self.p) * self.df

    def p_applied(self) -> float:
        """The signal the flows react to now: p' at ``t - R(t)`` [probability]."""
        return self._lookup(self._pe, self.R / self.dt, self.p_effective())

    def observe(self) -> tuple[float, float, float, float, float, float]:
        """``(q, W, R, p, p_applied, arrival_rate)`` now, for the telemetry.

        The values of :attr:`q`, :meth:`mean_window`, :attr:`R`, :attr:`p`,
        :meth:`p_applied` and :meth:`arrival_rate`; a model may compute them
        together (the fluid model does, with R once).
        """
        return (self.q, self.mean_window(), self.R, self.p, self.p_applied(),
                self.arrival_rate())

    def served(self) -> float:
        """Packets the link has transmitted so far (admitted, and no longer in the queue)."""
        return self._y - self.q

    def head_sojourn(self) -> float:
        """The sojourn time of the fluid leaving the queue now [s]: now minus the time it entered.

        FIFO: the fluid that leaves now entered when the packets admitted so far first
        reached those that have left so far (``_y - q``); found in the history of ``_y``
        (one entry per step, linearly interpolated).  0 with an empty queue; the
        ``q_init`` packets entered at t = 0; a sojourn longer than the history kept is
        taken as the oldest kept (only after a large change of C or Tp).
        """
        q = self.q
        if q <= 0.0:
            return 0.0
        left = self._y - q                 # packets that have left so far
        k = self.k
        if left <= self._q_init:           # still the packets of t = 0
            return k * self.dt
        ring, L = self._yr, self._L
        # the ring holds _y of steps k-L .. k-1 at index step % L, non-decreasing in the step:
        # indices j .. L-1 (the older steps, and the fill value before t = 0) then 0 .. j-1
        j = k % L
        if j and ring[L - 1] < left:
            i = bisect_left(ring, left, 0, j)           # the first step with _y >= left ...
            step = k - j + i
        else:
            i = bisect_left(ring, left, j, L)
            step = k - L + (i - j)
            if i == j:                                  # ... older than the history kept
                return min(k, L) * self.dt
        b = ring[i] if step < k else self._y
        a = ring[(step - 1) % L]
        return (k - step + (b - left) / (b - a)) * self.dt

    def flows_open(self, window: float) -> float:
        """Flows open at the router now, as its connection tracking counts them [flows]: N
        (every flow of the fluid model sends all the time: its window is at least 1).
        ``window`` [s]: a flow silent that long counts as gone."""
        return self.N

    def propagation_delay(self) -> float:
        """The round trip without queueing of the packets acknowledged now [s]: Tp."""
        return self.Tp

    def departure_rate(self) -> float:
        """Packets/s leaving the queue now: C while it is not empty, else what arrives."""
        if self.q > 0.0:
            return self.C
        return min(self.arrival_rate(), self.C)

    def arrival_rate(self) -> float:  # pragma: no cover - defined by the models
        raise NotImplementedError

    def mean_window(self) -> float:  # pragma: no cover - defined by the models
        raise NotImplementedError

    def run(self, n: int) -> None:  # pragma: no cover - defined by the models
        raise NotImplementedError

