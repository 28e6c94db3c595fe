"""The tuner's push bookkeeping: generations, designs, confirmation, re-push (pure: no rclpy).

The ``aqm_tuner`` node is wiring around one :class:`PushBookkeeping`; every
decision below is made here and unit-tested without ROS
(``src/aqm_tuner/test/test_push.py``).

Generations
    Every accepted request for a design (the start-up values, a parameter change
    that touches a design parameter, a ``~/retune`` call) gets the next
    *generation* number and is answered at once; the design itself runs in a
    worker (:meth:`PushBookkeeping.take_job`).  A request that arrives while a
    design runs supersedes it: the running design's result is discarded when it
    ends, and only the newest waiting request is designed next (requests in
    between are never designed).  A design that fails (it should not, for a
    request that passed the cheap check) is reported for its generation; the
    controller keeps what it holds.

What the controller should hold (the *target*)
    The controller values of the newest successful design.  While a newer
    generation is designing, or after it failed, the target stays the previous
    design's: a re-push on drift keeps the controller at its gains.

Pushes
    One push in flight at a time (:meth:`start_push`, :meth:`push_done`).  A push
    is *wanted* after a design of the current generation (when ``auto_push`` is
    on, or the request forced it: the retune service), after a drift or restart
    of the controller (:meth:`observed`, only with ``auto_push``) and when a
    newer design arrived while a push was in flight.  A push that gets no answer
    within the push timeout counts as failed (:meth:`expire_push`); its late
    answer is ignored.

The retune service, one call at a time (issue 18, defect 5)
    :meth:`begin_retune` accepts a ``~/retune`` request only while no other one
    is in progress (from its acceptance until the node's :meth:`end_retune`,
    after it answered); otherwise it returns the generation in progress and the
    service answers at once ``busy: design N in progress``.  Before, 50
    concurrent calls queued behind one another: 10 were answered within 60 s,
    the rest waited without a word.  Parameter changes are never busy: they
    supersede a running design as before.

A restarted tuner and newer gains (issue 18, defect 3)
    The controller carries the network its gains were designed for
    (``design_network`` = [N, C, Tp, q0], pushed with the gains).  Before its
    first push a starting tuner reads it (:func:`adopted_network`): when it holds
    a network other than the tuner's own start-up values (a retune at run time,
    by a tuner that has since been restarted), the tuner adopts it: its own N, C,
    Tp, q0 become the controller's, it says so, and it designs and pushes for
    that network; nothing designed before the adoption is pushed
    (:meth:`startup_checked`).  Until the check is done nothing is pushed.

What the latched result says (:meth:`status`, :func:`result_values`)
    ``generation`` (the newest accepted request), its ``state`` (``designing``,
    ``designed`` or ``failed``), its design (``None`` unless designed),
    ``pushed`` (the controller confirmed this generation's design) and the last
    push or design error.  A request is *settled* when its generation, or a newer
    one, was pushed, failed to design or failed to push; :meth:`wait_settled` is
    what the retune service answers with.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from aqm_common.jsonutil import dumps, from_json

__all__ = ["DESIGNING", "DESIGNED", "FAILED", "DesignJob", "Push", "Status", "Outcome",
           "PushBookkeeping", "result_values", "design_from_result", "busy_message", "NETWORK_KEYS",
           "design_network", "adopted_network"]

DESIGNING, DESIGNED, FAILED = "designing", "designed", "failed"

#: settled generations remembered for waiters (older ones are forgotten)
_KEEP_SETTLED = 64


@dataclass(frozen=True)
class DesignJob:
    """A design to run: for ``values`` (the tuner's complete parameter values)."""

    generation: int
    values: Mapping[str, Any]
    why: str


@dataclass(frozen=True)
class Push:
    """One push: ``target`` (controller parameter values) of the design of ``generation``."""

    generation: int
    target: Mapping[str, float]
    started: float = 0.0   # clock time it was sent [s]


@dataclass(frozen=True)
class Status:
    """What the tuner's latched result says."""

    #: the newest accepted request (0: none yet)
    generation: int
    #: DESIGNING, DESIGNED or FAILED (of ``generation``)
    state: str
    #: the design of ``generation`` (``DesignResult.to_dict()``); None unless DESIGNED
    design: Mapping[str, Any] | None
    #: the controller confirmed the design of ``generation``
    pushed: bool
    #: why the last push failed ("" when it did not)
    push_error: str
    #: why the design of ``generation`` failed ("" unless FAILED)
    design_error: str
    #: what the request was (``start-up``, ``parameter change N=40.0``, ``retune service``)
    why: str


@dataclass(frozen=True)
class Outcome:
    """How a request settled (what the retune service answers)."""

    success: bool
    #: the generation that settled it (the request's own or a newer one)
    generation: int
    design: Mapping[str, Any] | None
    reason: str = ""


@dataclass
class _Settled:
    success: bool
    reason: str
    design: Mapping[str, Any] | None


class PushBookkeeping:
    """The push protocol's state; thread-safe (one lock, one condition).

    ``auto_push``: push every design and re-push on drift (the node keeps it equal
    to its parameter).  ``clock``: monotonic seconds (injectable for tests).
    ``startup_check``: push nothing until :meth:`startup_checked` (the node: until
    the controller's ``design_network`` was read).
    """

    def __init__(self, auto_push: bool = True, clock: Callable[[], float] = time.monotonic,
                 startup_check: bool = False) -> None:
        self._cond = threading.Condition()
        self._clock = clock
        self.auto_push = auto_push
        self._generation = 0
        self._state = DESIGNING
        self._why = ""
        self._design: Mapping[str, Any] | None = None
        self._design_error = ""
        self._designed_at: float | None = None     # when the current generation was designed
        self._target: dict[str, float] | None = None
        self._target_generation = 0
        self._target_design: Mapping[str, Any] | None = None
        self._pending: DesignJob | None = None
        self._running: DesignJob | None = None
        self._force_from: int | None = None        # a retune service request waiting for its push
        self._retune: int | None = None            # the retune service request in progress
        #: no push before the controller's design network was read (:meth:`startup_checked`)
        self._startup_check = startup_check
        self._min_push_generation = 0              # designs of older generations are not pushed
        self._wanted = False
        self._in_flight: Push | None = None
        self._pushes = 0                           # pushes started (read tokens)
        self._pushed_generation = 0
        self._push_error = ""
        self._settled: dict[int, _Settled] = {}
        self._closed = False

    # ------------------------------------------------------------ requests
    def request(self, values: Mapping[str, Any], why: str, force_push: bool = False) -> DesignJob:
        """Accept a request for a design of ``values``; return its job (a new generation).

        ``force_push``: push its design even when ``auto_push`` is off (the retune service).
        """
        with self._cond:
            self._generation += 1
            job = DesignJob(self._generation, dict(values), why)
            self._pending = job
            self._state, self._why, self._design = DESIGNING, why, None
            self._design_error, self._designed_at = "", None
            if force_push and self._force_from is None:
                self._force_from = job.generation
            self._cond.notify_all()
            return job

    def begin_retune(self, values: Mapping[str, Any], why: str = "retune service") -> tuple[DesignJob | None, int]:
        """A ``~/retune`` request: ``(job, job.generation)``, or ``(None, g)`` while the retune
        service's request of generation ``g`` is still in progress (busy: nothing changes)."""
        with self._cond:
            if self._retune is not None and not self._closed:
                return None, self._retune
            job = self.request(values, why, force_push=True)
            self._retune = job.generation
            return job, job.generation

    def end_retune(self, generation: int) -> None:
        """The retune service answered the request of ``generation``: the next may begin."""
        with self._cond:
            if self._retune == generation:
                self._retune = None

    def take_job(self, timeout: float | None = None) -> DesignJob | None:
        """For the design worker: block until a job waits; None when closed (or on timeout)."""
        with self._cond:
            self._cond.wait_for(lambda: self._pending is not None or self._closed, timeout)
            if self._closed or self._pending is None:
                return None
            job, self._pending = self._pending, None
            self._running = job
            return job

    def is_current(self, job: DesignJob) -> bool:
        """Whether ``job`` is still the newest request (not superseded)."""
        with self._cond:
            return job.generation == self._generation and not self._closed

    def designed(self, job: DesignJob, design: Mapping[str, Any], target: Mapping[str, float]) -> bool:
        """The design of ``job`` is done.  False: superseded (or closed), discarded."""
        with self._cond:
            if not self._job_ended(job):
                return False
            self._state, self._design = DESIGNED, design
            self._designed_at = self._clock()
            self._target, self._target_generation = dict(target), job.generation
            self._target_design = design
            self._push_error = ""
            if self._push_allowed():
                self._wanted = True
            self._cond.notify_all()
            return True

    def design_failed(self, job: DesignJob, reason: str) -> bool:
        """The design of ``job`` raised.  False: superseded (or closed), ignored.

        The target stays what it was: the controller keeps its gains.
        """
        with self._cond:
            if not self._job_ended(job):
                return False
            self._state, self._design_error = FAILED, reason
            self._settle(job.generation, False, f"design failed: {reason}", None)
            self._cond.notify_all()
            return True

    def _job_ended(self, job: DesignJob) -> bool:
        """The worker is done with ``job``; whether its result still counts (the lock is held).

        False when a newer request superseded it or the bookkeeping is closed.
        """
        if self._running is job:
            self._running = None
        return job.generation == self._generation and not self._closed

    # --------------------------------------------------------------- pushes
    def _push_allowed(self) -> bool:
        return self.auto_push or (self._force_from is not None
                                  and self._force_from <= self._target_generation)

    @property
    def startup_check_pending(self) -> bool:
        """The controller's design network has not been read yet (nothing is pushed until then)."""
        with self._cond:
            return self._startup_check

    def startup_checked(self, adopt: bool) -> None:
        """The controller's design network was read; ``adopt``: the tuner adopts it.

        With ``adopt`` nothing designed so far is pushed: the next request (the
        adopted network, which the node sets on itself next) is.
        """
        with self._cond:
            self._startup_check = False
            if adopt:
                self._min_push_generation = self._generation + 1
                self._wanted = False
            self._cond.notify_all()

    def cancel_adoption(self) -> None:
        """The adopted network was refused: push the tuner's own design after all."""
        with self._cond:
            self._min_push_generation = 0
            self._wanted = self._target is not None and self._push_allowed()

    def _pushable(self) -> bool:
        return not self._startup_check and self._target_generation >= self._min_push_generation

    def start_push(self, ready: bool) -> Push | None:
        """The push to send now, if one is wanted and possible (``ready``: the controller is there)."""
        with self._cond:
            if (self._closed or not ready or not self._wanted or self._target is None
                    or self._in_flight is not None or not self._pushable()):
                return None
            self._wanted = False
            self._pushes += 1
            self._in_flight = Push(self._target_generation, dict(self._target), self._clock())
            return self._in_flight

    def push_done(self, push: Push, ok: bool, reason: str = "") -> bool:
        """The controller answered ``push``.  Returns whether another push is wanted now.

        An answer to a push that is no longer in flight (expired) is ignored.
        """
        with self._cond:
            if push is not self._in_flight:
                return False
            self._in_flight = None
            if ok:
                self._pushed_generation = max(self._pushed_generation, push.generation)
                self._push_error = ""
                self._settle(push.generation, True, "", self._design_of(push.generation))
            else:
                self._push_error = reason or "refused"
                self._settle(push.generation, False, f"push failed: {self._push_error}",
                             self._design_of(push.generation))
            self._cond.notify_all()
            return self._wanted and self._target is not None and not self._closed

    def expire_push(self, timeout: float) -> Push | None:
        """Give up on a push in flight for longer than ``timeout`` [s]; return it (or None).

        It counts as failed (its late answer is ignored) and the push is wanted again.
        """
        with self._cond:
            push = self._in_flight
            if push is None or self._clock() - push.started < timeout:
                return None
            self._in_flight = None
            self._push_error = f"no answer within {timeout:g} s"
            self._settle(push.generation, False, f"push failed: {self._push_error}",
                         self._design_of(push.generation))
            if self._push_allowed():
                self._wanted = True
            self._cond.notify_all()
            return push

    def read_token(self) -> tuple[int, list[str]] | None:
        """Before reading the controller's values for a drift check: a token and the names.

        None when there is nothing to compare (no target, ``auto_push`` off, a push in flight).
        """
        with self._cond:
            if (not self.auto_push or self._target is None or self._in_flight is not None
                    or not self._pushable()):
                return None
            return self._pushes, list(self._target)

    def observed(self, token: tuple[int, list[str]], values: Mapping[str, Any]) -> dict[str, Any]:
        """The controller's values as read with ``token``; return those that differ from the target.

        A difference makes a push wanted (a restarted controller comes back with
        its start-up values, a hand-tuned one with other gains).  A read that
        overlapped a push (token out of date) is ignored.
        """
        with self._cond:
            if (token[0] != self._pushes or self._in_flight is not None or self._target is None
                    or not self.auto_push or list(self._target) != token[1]):
                return {}
            differ = {k: values.get(k) for k in self._target if values.get(k) != self._target[k]}
            if differ:
                self._wanted = True
            return differ

    # ------------------------------------------------------------- results
    def status(self) -> Status:
        with self._cond:
            return Status(self._generation, self._state, self._design,
                          self._state == DESIGNED and self._pushed_generation >= self._generation,
                          self._push_error, self._design_error, self._why)

    @property
    def target(self) -> dict[str, float] | None:
        with self._cond:
            return None if self._target is None else dict(self._target)

    @property
    def running(self) -> DesignJob | None:
        """The job whose design runs now (None between designs)."""
        with self._cond:
            return self._running

    def wait_settled(self, generation: int, push_timeout: float) -> Outcome:
        """Block until request ``generation`` is settled (see the module docstring).

        ``push_timeout`` [s] counts from the moment its design (or a newer one)
        is done: a controller that is not there by then makes the outcome a
        failure.  A design is waited for as long as it runs.
        """
        with self._cond:
            while True:
                if self._closed:
                    return Outcome(False, self._generation, None, "the tuner is shutting down")
                settled = min((g for g in self._settled if g >= generation), default=None)
                if settled is not None:
                    s = self._settled[settled]
                    return Outcome(s.success, settled, s.design, s.reason)
                timeout = None
                if self._state == DESIGNED and self._designed_at is not None:
                    timeout = self._designed_at + push_timeout - self._clock()
                    if timeout <= 0:
                        return Outcome(False, self._generation, self._design,
                                       "not pushed within {:g} s: {}".format(
                                           push_timeout, self._push_error or "controller not available"))
                self._cond.wait(timeout)

    def close(self) -> None:
        """Stop: the worker's :meth:`take_job` returns None, waiters return, results are discarded."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    # ------------------------------------------------------------- helpers
    def _design_of(self, generation: int) -> Mapping[str, Any] | None:
        return self._target_design if generation == self._target_generation else None

    def _settle(self, generation: int, success: bool, reason: str, design) -> None:
        if generation in self._settled:
            return
        self._settled[generation] = _Settled(success, reason, design)
        if self._force_from is not None and generation >= self._force_from:
            self._force_from = None
        for g in [g for g in self._settled if g < generation - _KEEP_SETTLED]:
            del self._settled[g]


#: the tuner's values the controller's ``design_network`` holds, in order
NETWORK_KEYS = ("N", "C", "Tp", "q0")


def design_network(values: Mapping[str, Any]) -> list[float]:
    """The ``design_network`` pushed with a design of the tuner's ``values``: [N, C, Tp, q0]."""
    return [float(values[k]) for k in NETWORK_KEYS]


def adopted_network(controller: Any, own: Mapping[str, Any]) -> dict[str, float] | None:
    """The network a starting tuner adopts from the controller's ``design_network``, or None.

    None when the controller holds none (not 4 finite numbers, or all 0: not set by a
    tuner) or the same network as the tuner's own values ``own``.
    """
    try:
        net = [float(x) for x in controller]
    except (TypeError, ValueError):
        return None
    if len(net) != len(NETWORK_KEYS) or not all(x == x and abs(x) != float("inf") for x in net):
        return None
    if all(x == 0.0 for x in net) or net == design_network(own):
        return None
    return dict(zip(NETWORK_KEYS, net))


def busy_message(generation: int) -> str:
    """The retune service's answer while another call's design is in progress."""
    return f"busy: design {generation} in progress"


# ------------------------------------------------------------ the result message
def result_values(status: Status) -> dict[str, Any]:
    """The key/values of the tuner's result message (``~/result``, one DiagnosticStatus).

    ``generation`` and ``pushed`` (0/1) are numbers; ``state``, ``push_error`` and
    ``design_error`` text; ``why`` the request (``start-up``, ``parameter change N=40.0``,
    ``adaptive retune (band) for the estimated network N = 60, ...``); ``design`` the design
    of ``generation`` as one JSON value (:func:`aqm_common.jsonutil.dumps` of
    ``DesignResult.to_dict()``: NaN is null, infinities are "inf"; its ``operating_point``
    names the network it was made for), ``null`` unless ``state`` is ``designed``.
    """
    return {"generation": float(status.generation), "state": status.state,
            "pushed": float(status.pushed), "push_error": status.push_error,
            "design_error": status.design_error, "why": status.why, "design": dumps(status.design)}


def design_from_result(values: Mapping[str, Any]) -> dict[str, Any] | None:
    """The design in a result message's key/values (see :func:`result_values`), or None.

    The inverse of the encoding: ``dumps`` of the value returned equals the
    published JSON (the same document ``aqm simulate --json`` writes for the design).
    """
    text = values.get("design")
    if values.get("state") != DESIGNED or not isinstance(text, str):
        return None
    return from_json(text)
