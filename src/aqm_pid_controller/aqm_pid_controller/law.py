"""What every control law shares: the sample guard, the output limits, the parameters.

Pure Python (no rclpy).  A law is driven one queue sample at a time::

    p = law.update(t, q)        # t [s] = ns_to_sec(stamp), q [packets]
    p = law.update(t, q, sojourn, served)   # with the plant's queue measurements (PIE uses them)

and :meth:`Law.update` decides, before the law's own mathematics runs, what
kind of sample it is (``law.kind`` after the call):

``invalid``
    q (or t) not finite, q < 0, or q > ``q_max``: ignored and counted
    (``invalid_samples``); the answer is the held p (the last output).  It
    does not move the time base.
``first``
    the first valid sample.  With a pending :meth:`Law.take_over` the law's
    state is initialised so that this sample answers the p in force (each law
    documents how); otherwise the sample initialises the zero state: there is
    no interval, so nothing is integrated and the derivative starts at zero
    (no spike).
``reset``
    a sample whose stamp is not later than the previous one (a repeated or
    backward stamp: the simulation was reset).  The law's state is reset
    (``resets`` counts them) and the sample is then a first sample.
``gap``
    a sample more than ``stale_timeout`` after the previous one (by stamp):
    the law keeps what it has learnt (the PID's integral term, PIE's drop
    probability, RED's average) but integrates nothing over the gap; the
    sample restarts the law like a first sample that keeps its memory
    (``gaps`` counts them).
``step``
    the normal case, with the measured interval ``dt = t - t_prev`` > 0.

Bounded arithmetic: ``q_max`` and the ranges of the parameter table keep every
intermediate value of every law finite (docs/controller.md); a sample outside
them never reaches the mathematics.

What a running controller adds around a law (the stale-input fail-safe, the
interval and latency statistics, lost samples, the take-over from a running
plant) is :class:`aqm_pid_controller.supervisor.LawSupervisor`, which the node
wires; ``aqm simulate`` drives the bare law.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from aqm_common.params import ParameterError, resolve, validate_all

from .params import SPECS, check

__all__ = ["Law", "clamp", "MARK_INDEPENDENT"]

_NAN = float("nan")

#: ``marking`` of every law but RED: a router marks each packet independently with p
MARK_INDEPENDENT = 0.0


def clamp(x: float, lo: float, hi: float) -> float:
    """``x`` limited to [lo, hi] (lo <= hi)."""
    if x > hi:
        return hi
    if x < lo:
        return lo
    return x


class Law:
    """Base class of the control laws: the sample guard, output limits, parameters.

    Subclasses set :attr:`name` and :attr:`PARAMETERS` (the parameters they use
    unchanged, read into attributes at construction and after every parameter
    change) and implement ``_configure()`` (what else follows from
    ``self.values``; called right after the parameters are read), ``_init()``
    (the initial state), ``_sample(t, q, dt)`` (the law's mathematics; ``dt``
    is None for a sample without a preceding interval, i.e. a first or gap
    sample; returns p within the output limits), ``_take_over(t, q, p)`` (the
    first sample of a law that takes over from a running loop: initialise the
    state so that the answer is p, which is within the output limits; return
    the answer), ``_rebase()`` (optional: what a gap sample must forget) and
    ``_state()`` (law-specific state keys).
    """

    name = "law"
    #: the parameters every law reads into attributes (as :attr:`PARAMETERS`)
    COMMON_PARAMETERS = ("p_min", "p_max", "q_max", "stale_timeout")
    #: the law's own parameters it uses unchanged: ``kp`` is read into ``self.kp``, a
    #: prefixed ``pie.alpha`` into ``self.alpha`` (before every ``_configure()``)
    PARAMETERS: tuple[str, ...] = ()

    def __init__(self, values: Mapping[str, Any] | None = None) -> None:
        values = resolve(SPECS, values)
        reason = check(values)
        if reason:
            raise ParameterError(reason)
        if values["law"] != self.name:
            raise ParameterError(f"law = {values['law']!r} does not match {type(self).__name__}")
        self.values: dict[str, Any] = values
        self.samples = 0
        self.invalid_samples = 0
        #: the plant's measurements that came with the last valid sample (None: not given):
        #: the sojourn time of the packet that left its queue last [s] and the packets its link
        #: has served so far (queue_length point.y, point.z; docs/interfaces.md)
        self.sojourn: float | None = None
        self.served: float | None = None
        self.resets = 0
        self.gaps = 0
        #: how a router that marks packet by packet should space the marks (RED only;
        #: :data:`MARK_INDEPENDENT` otherwise); sent with every answer
        self.marking = MARK_INDEPENDENT
        #: what the last sample was: 'invalid', 'first', 'reset', 'gap' or 'step' ('' before any)
        self.kind = ""
        self._read_parameters()
        self._configure()
        self._restart()

    # ----------------------------------------------------------------- parameters
    def _read_parameters(self) -> None:
        v = self.values
        for key in self.COMMON_PARAMETERS + self.PARAMETERS:
            setattr(self, key.rpartition(".")[2], v[key])

    def set_params(self, changed: Mapping[str, Any]) -> None:
        """Apply a set of parameter changes at once (all or nothing), effective from the next sample.

        The values are validated against :data:`~aqm_pid_controller.params.SPECS`
        and :func:`~aqm_pid_controller.params.check`; on a refused set
        :class:`~aqm_common.params.ParameterError` is raised and nothing
        changes.  The law's state is kept, so a change is bumpless in the sense
        each law documents (the PID: :mod:`aqm_pid_controller.pid`).
        """
        changed = validate_all(SPECS, {k: v for k, v in changed.items() if k != "use_sim_time"})
        if "law" in changed and changed["law"] != self.values["law"]:
            raise ParameterError(f"law = {changed['law']!r}: the law of a running controller is "
                                 f"fixed ({self.values['law']!r}); make a new one with make_law")
        candidate = dict(self.values)
        candidate.update(changed)
        reason = check(candidate, changed)
        if reason:
            raise ParameterError(reason)
        self.values = candidate
        self._read_parameters()
        self._configure()

    # ----------------------------------------------------------------- the guard
    def _restart(self) -> None:
        """Back to the state before the first sample (counters are kept)."""
        self._t_prev: float | None = None
        self._takeover: float | None = None
        self._init()
        self._p = self._initial_p()
        self.t = _NAN
        self.q = _NAN
        self.dt = _NAN

    def reset(self) -> None:
        """Forget the run: the next sample is a first sample (from the zero state)."""
        self._restart()

    def take_over(self, p: float) -> None:
        """Take over from a running loop whose p in force is ``p``.

        Effective only before the law's first sample (after construction or
        :meth:`reset`; otherwise ignored): the first valid sample initialises
        the state so that its answer is ``p`` clamped to the output limits,
        changing the zero state as little as the law allows (each law documents
        how).  Raises ValueError for a ``p`` that is not a number in [0, 1].
        """
        if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
            raise ValueError(f"take_over: p = {p!r} must be a number in [0, 1]")
        if self._t_prev is None:
            self._takeover = self.clip(float(p))

    def _initial_p(self) -> float:
        """The held p before the first sample."""
        return self.clip(0.0)

    def clip(self, p: float) -> float:
        """``p`` clamped to the output limits [p_min, p_max]."""
        return clamp(p, self.p_min, self.p_max)

    def admissible(self, t: float, q: float) -> bool:
        """Whether the guard takes the sample (not ``invalid``): q in [0, q_max], t finite."""
        # comparisons are False for NaN: this also refuses q = nan
        return 0.0 <= q <= self.q_max and -math.inf < t < math.inf

    def update(self, t: float, q: float, sojourn: float | None = None,
               served: float | None = None) -> float:
        """Process the queue sample q [packets] stamped t [s]; return p in [p_min, p_max].

        ``sojourn`` [s] and ``served`` [packets]: the plant's measurements with the sample
        (the sojourn time of the packet that left its queue last, the packets its link has
        served so far), which PIE's queue-delay estimators use (:attr:`sojourn`,
        :attr:`served`); the other laws ignore them.  None: not given.
        """
        if not self.admissible(t, q):
            self.invalid_samples += 1
            self.kind = "invalid"
            return self._p
        self.sojourn, self.served = sojourn, served
        t_prev = self._t_prev
        dt: float | None = None
        if t_prev is None:
            self.kind = "first"
        elif t <= t_prev:
            self.resets += 1
            self._restart()
            self.kind = "reset"
        elif t - t_prev > self.stale_timeout:
            self.gaps += 1
            self._rebase()
            self.kind = "gap"
        else:
            dt = t - t_prev
            self.kind = "step"
        takeover = self._takeover
        if takeover is not None:
            self._takeover = None
            p = self._take_over(t, q, takeover)
        else:
            p = self._sample(t, q, dt)
        self._p = p
        self._t_prev = t
        self.t = t
        self.q = q
        self.dt = _NAN if dt is None else dt
        self.samples += 1
        return p

    @property
    def p(self) -> float:
        """The held output: the last answer (before the first sample, the initial p)."""
        return self._p

    # ----------------------------------------------------------------- state
    def state(self) -> dict[str, Any]:
        """Flat key -> value dict of the law (the ``ctl.*`` columns of a trace; docs/interfaces.md)."""
        # one dict display (cheaper than item by item): it is built for every sample
        return {"t": self.t, "q": self.q, "p": self._p, **self._state(), "dt": self.dt,
                "marking": self.marking, "samples": float(self.samples),
                "invalid_samples": float(self.invalid_samples), "resets": float(self.resets),
                "gaps": float(self.gaps), "law": self.name}

    # ----------------------------------------------------------------- hooks
    def _configure(self) -> None:  # pragma: no cover - every law overrides
        raise NotImplementedError

    def _init(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def _rebase(self) -> None:
        """Before a gap sample: forget what refers to the previous sample (default: nothing)."""

    def _sample(self, t: float, q: float, dt: float | None) -> float:  # pragma: no cover
        raise NotImplementedError

    def _take_over(self, t: float, q: float, p: float) -> float:  # pragma: no cover
        raise NotImplementedError

    def _state(self) -> dict[str, Any]:
        return {}
