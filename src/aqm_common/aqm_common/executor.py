"""An rclpy executor that keeps its wait set between waits (imports rclpy).

rclpy's executors (Jazzy, 7.1) rebuild the whole wait set at every wait: for
every node they filter every subscription, timer, client, service, guard
condition and QoS-event waitable through the callback groups, enter each
handle in a context stack, construct a new ``rcl_wait_set_t``, and afterwards
look every entity up again; then each ready callback becomes a
:class:`rclpy.task.Task` wrapping a coroutine.  A node of this stack has about
twenty entities (its six parameter services, the type-description service,
``/parameter_events`` and ``/rosout`` with their QoS-event handlers, its own
topics), and the lockstep loop waits two or three times per sample: measured
with py-spy on the three nodes in one process, half of all the CPU time went to
building wait sets (docs/performance.md).  rclpy's experimental
``EventsExecutor`` would avoid it, but in the Jazzy wheel it busy-waits and
ignores callback groups (docs/performance.md, "Tried").

:class:`LoopExecutor` does what :class:`rclpy.executors.SingleThreadedExecutor`
does with three differences of cost, and one of timing:

- the entities, their handles and the wait set are built once and reused while
  no node gains or loses an entity (checked by identity after every wait that saw the
  executor woken, which rclpy nodes do at every entity they make or destroy, and at
  least every :data:`PLAN_CHECK_PERIOD`); the
  QoS-event waitables (incompatible QoS, incompatible type: a pair for every publisher
  and subscription) are waited on once every :data:`EVENTS_PERIOD` (0.1 s) instead of
  at every wait, so such an event is handled up to 0.1 s later; the services (six
  parameter services and a type-description service per node) are waited on once every
  :data:`SERVICES_PERIOD` (10 ms) while the loop's traffic keeps the executor busy, so a
  request waits up to 10 ms more (an idle executor waits on them at once: the wait without
  them is bounded to the period's end, the next one holds them);
- a ready subscription, timer or service whose callback is a plain function is
  taken and called directly, without a Task; everything else (clients' responses,
  guard conditions, QoS events, coroutine callbacks, the tasks that futures' done
  callbacks create) goes through rclpy's own handler and task machinery;
- callbacks of a :class:`~rclpy.callback_groups.ReentrantCallbackGroup` run in a
  small thread pool (``num_threads``), as a ``MultiThreadedExecutor`` runs them, so
  a callback that waits (the tuner's ``~/retune`` waits for its push) cannot stall
  the others; every other callback runs in the spinning thread, one at a time.

The readiness order within one wait is rclpy's: waitables, then per node its
timers, subscriptions, guard conditions, clients, services.
"""

from __future__ import annotations

import inspect
import os
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor, ShutdownException,
                             SingleThreadedExecutor)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.waitable import NumberOfEntities

__all__ = ["LoopExecutor", "make_executor", "EXECUTOR_ENV"]

_SUB, _TIMER, _SERVICE, _SLOW = 0, 1, 2, 3
#: [s] the QoS-event waitables are in one wait of every this long (see LoopExecutor._wait)
EVENTS_PERIOD = 0.1
#: [s] the services (every node's six parameter services and its type-description
#: service) are in one wait of every this long (see LoopExecutor._wait)
SERVICES_PERIOD = 0.01
#: [s] the plan (entities, wait set) is checked against the nodes at least every this long,
#: also without a wake of the executor (see LoopExecutor._current_plan), and so is the
#: context
PLAN_CHECK_PERIOD = 1.0
#: [s] after a wait that saw the SIGINT/SIGTERM guard condition, every wait checks the
#: context for this long: rclpy's signal handler triggers that guard condition first and
#: shuts the contexts down after it, at the rcl level, without the wake of the context's
#: on_shutdown callbacks (rclpy/src/rclpy/signal_handler.cpp, Jazzy)
SIGNAL_WATCH = 1.0


def _timeout_nsec(timeout_sec) -> int:
    if timeout_sec is None or timeout_sec < 0:
        return -1
    return int(float(timeout_sec) * 1e9)


class _Plan:
    """The entities of one set of nodes and the wait set that holds them."""

    __slots__ = ("key", "wait_set", "handles", "service_handles", "sub_handles",
                 "client_handles", "timer_handles", "guard_handles", "wake_pointers",
                 "signal_pointer", "subs", "timers", "clients", "services", "guards", "waitables",
                 "order", "index", "node_guards")

    def __init__(self, key, executor: "LoopExecutor", nodes) -> None:
        self.key = key
        self.subs, self.timers, self.clients, self.services = [], [], [], []
        self.guards, self.waitables = [], []
        for node in nodes:
            self.subs += [(s, node) for s in node._subscriptions]
            self.timers += [(t, node) for t in node._timers]
            self.clients += [(c, node) for c in node._clients]
            self.services += [(s, node) for s in node._services]
            self.guards += [(g, node) for g in node._guards]
            self.waitables += [(w, node) for w in node.waitables]
        count = NumberOfEntities(len(self.subs), len(self.guards) + 2, len(self.timers),
                                 len(self.clients), len(self.services))
        for w, _node in self.waitables:
            count += w.get_num_entities()
        self.wait_set = _rclpy.WaitSet(count.num_subscriptions, count.num_guard_conditions,
                                       count.num_timers, count.num_clients, count.num_services,
                                       count.num_events, executor.context.handle)
        #: what is added to the wait set, in rclpy's order (the executor's two guard
        #: conditions last)
        self.sub_handles = [s.handle for s, _ in self.subs]
        self.client_handles = [c.handle for c, _ in self.clients]
        self.service_handles = [s.handle for s, _ in self.services]
        self.timer_handles = [t.handle for t, _ in self.timers]
        self.guard_handles = ([g.handle for g, _ in self.guards]
                              + [executor._guard.handle, executor._sigint_gc.handle])
        #: what is entered (its use count held) during a wait, as rclpy's executor does, so
        #: that an entity destroyed meanwhile by another thread is destroyed after the wait
        #: (the services' only in the waits that hold them)
        self.handles = self.sub_handles + self.client_handles + self.timer_handles + self.guard_handles
        #: the executor's guard (``wake()``: an entity made or destroyed, a node added or
        #: removed, the context shut down, ``shutdown()``) and its SIGINT guard condition
        self.wake_pointers = frozenset((executor._guard.handle.pointer,
                                        executor._sigint_gc.handle.pointer))
        self.signal_pointer = executor._sigint_gc.handle.pointer
        #: per node, in rclpy's order: (kind, pointer kind, entity, node)
        self.order = []
        for node in nodes:
            for t in node._timers:
                self.order.append((_TIMER if self._plain(t) else _SLOW, "timer", t, node))
            for s in node._subscriptions:
                self.order.append((_SUB if self._plain(s) else _SLOW, "subscription", s, node))
            for g in node._guards:
                self.order.append((_SLOW, "guard_condition", g, node))
            for c in node._clients:
                self.order.append((_SLOW, "client", c, node))
            for s in node._services:
                self.order.append((_SERVICE if self._plain(s) else _SLOW, "service", s, node))
        #: per kind of pointer: {rcl pointer: position in ``order``}
        self.index = {k: {} for k in ("subscription", "timer", "client", "service")}
        self.node_guards = []
        for i, (_kind, ptr_kind, entity, _node) in enumerate(self.order):
            if ptr_kind == "guard_condition":
                self.node_guards.append(i)
            else:
                self.index[ptr_kind][entity.handle.pointer] = i

    @staticmethod
    def _plain(entity) -> bool:
        cb = entity.callback
        return cb is not None and not inspect.iscoroutinefunction(cb)


class LoopExecutor(SingleThreadedExecutor):
    """rclpy's single-threaded executor with a kept wait set (see the module docstring).

    ``num_threads``: the pool for callbacks of reentrant callback groups (made when
    the first such callback is ready).
    """

    def __init__(self, *, num_threads: int = 4, context=None) -> None:
        super().__init__(context=context)
        self._plan: _Plan | None = None
        self._ready: deque = deque()
        self._events_waited = -float("inf")
        self._services_waited = -float("inf")
        #: set when a wait saw the executor woken: the next wait checks the plan
        self._plan_stale = True
        self._plan_checked = -float("inf")
        #: when a wait last saw the SIGINT/SIGTERM guard condition (see SIGNAL_WATCH)
        self._signal_seen = -float("inf")
        self._num_threads = num_threads
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        self._pool_error: BaseException | None = None
        #: held while a spin_once runs: shutdown() waits for it before it destroys anything
        self._spin_lock = threading.RLock()

    # ------------------------------------------------------------------ the wait set
    def _current_plan(self, now: float) -> _Plan:
        """The plan, checked against the nodes' entities after a wake of the executor (every
        rclpy node wakes its executor when it makes or destroys an entity, and the executor
        wakes when a node is added or removed) and at least every :data:`PLAN_CHECK_PERIOD` s;
        ``ExternalShutdownException`` when the context is found shut down."""
        plan = self._plan
        due = plan is None or self._plan_stale or now - self._plan_checked >= PLAN_CHECK_PERIOD
        # the context with the plan, and at every wait for a while after a signal: a shut-down
        # context does not always wake the executor (SIGNAL_WATCH)
        if (due or now - self._signal_seen < SIGNAL_WATCH) and not self.context.ok():
            raise ExternalShutdownException()
        if due:
            nodes = self.get_nodes()
            key = tuple((n, tuple(n._subscriptions), tuple(n._timers), tuple(n._clients),
                         tuple(n._services), tuple(n._guards), tuple(n.waitables)) for n in nodes)
            if plan is None or plan.key != key:
                plan = self._plan = _Plan(key, self, nodes)
            self._plan_stale = False
            self._plan_checked = now
        return plan

    def _wait(self, timeout_sec) -> None:
        """One wait; the ready entities are queued in rclpy's order.

        The QoS-event waitables (a pair for every publisher and subscription, each four
        Python calls per wait) are waited on once every :data:`EVENTS_PERIOD` s, the
        services (21 of the 37 entities of the one-process stack; each costs the wait in
        rmw_fastrtps an attach and a detach) once every :data:`SERVICES_PERIOD` s; the other
        waits are bounded to the next such one: an event is handled at most
        ``EVENTS_PERIOD``, a service request ``SERVICES_PERIOD`` late.
        """
        if self._is_shutdown:
            raise ShutdownException()
        now = time.monotonic()
        plan = self._current_plan(now)
        ws = plan.wait_set
        events = now - self._events_waited >= EVENTS_PERIOD
        services = events or now - self._services_waited >= SERVICES_PERIOD
        timeout = -1 if timeout_sec is None or timeout_sec < 0 else timeout_sec
        if not events and plan.waitables:
            left = EVENTS_PERIOD - (now - self._events_waited)
            timeout = left if timeout < 0 else min(timeout, left)
        if not services and plan.services:
            left = SERVICES_PERIOD - (now - self._services_waited)
            timeout = left if timeout < 0 else min(timeout, left)
        entered = []
        try:
            for h in plan.handles:
                h.__enter__()
                entered.append(h)
            if services:
                for h in plan.service_handles:
                    h.__enter__()
                    entered.append(h)
            if events:
                for w, _ in plan.waitables:
                    w.__enter__()
                    entered.append(w)
            self.context.handle.__enter__()
            entered.append(self.context.handle)
        except InvalidHandle:
            # an entity was destroyed under us: rebuild at the next wait
            for h in reversed(entered):
                h.__exit__(None, None, None)
            self._plan = None
            return
        queue = self._ready
        try:
            ws.clear_entities()
            for h in plan.sub_handles:
                ws.add_subscription(h)
            for h in plan.client_handles:
                ws.add_client(h)
            if services:
                for h in plan.service_handles:
                    ws.add_service(h)
                self._services_waited = now
            for h in plan.timer_handles:
                ws.add_timer(h)
            for h in plan.guard_handles:
                ws.add_guard_condition(h)
            if events:
                for w, _ in plan.waitables:
                    w.add_to_wait_set(ws)
                self._events_waited = now
            ws.wait(_timeout_nsec(timeout))
            if self._is_shutdown:
                raise ShutdownException()
            guards_ready = ws.get_ready_entities("guard_condition")
            if not plan.wake_pointers.isdisjoint(guards_ready):
                # woken: entities may have changed, the context may have been shut down
                self._plan_stale = True
                if plan.signal_pointer in guards_ready:
                    self._signal_seen = time.monotonic()
                if not self.context.ok():
                    raise ExternalShutdownException()
            hits = []
            for kind, table in plan.index.items():
                if table and (services or kind != "service"):
                    for ptr in ws.get_ready_entities(kind):
                        i = table.get(ptr)
                        if i is not None:
                            hits.append(i)
            if events:
                for w, node in plan.waitables:
                    if w.is_ready(ws):
                        queue.append((_SLOW, w, node))
        finally:
            for h in reversed(entered):
                h.__exit__(None, None, None)
        order = plan.order
        for i in plan.node_guards:
            entity = order[i][2]
            if entity.handle.pointer in guards_ready:
                entity._executor_triggered = True
            if entity._executor_triggered:
                hits.append(i)
        hits.sort()
        for i in hits:
            kind, ptr_kind, entity, node = order[i]
            if ptr_kind == "timer" and not entity.handle.is_timer_ready():
                continue   # rclpy's workaround for cancelled timers
            queue.append((kind, entity, node))

    # ------------------------------------------------------------------ running
    def spin(self) -> None:
        """rclpy's ``spin`` without its ``context.ok()`` before every callback: the waits
        check the context (after a wake, at least every :data:`PLAN_CHECK_PERIOD`, and at
        every wait for :data:`SIGNAL_WATCH` after a signal) and raise
        ``ExternalShutdownException`` once it is shut down (as rclpy's wait does)."""
        if not self.context.ok():
            return
        while not self._is_shutdown:
            self._spin_once_impl(None)

    def _run_tasks(self) -> bool:
        """Run the tasks rclpy's machinery queued (done callbacks of futures, coroutines)."""
        with self._tasks_lock:
            tasks = list(self._tasks)
        if not tasks:
            return False
        ran = False
        for task, _entity, _node in reversed(tasks):
            if not task.executing() and not task.done():
                task()
                ran = True
                if task.exception() is not None:
                    raise task.exception()
        with self._tasks_lock:
            self._tasks = [t for t in self._tasks if not t[0].done()]
        return ran

    def _spin_once_impl(self, timeout_sec=None, wait_condition=lambda: False) -> None:
        with self._spin_lock:
            self._spin_once_locked(timeout_sec, wait_condition)

    def _spin_once_locked(self, timeout_sec, wait_condition) -> None:
        error, self._pool_error = self._pool_error, None
        if error is not None:
            raise error        # a callback in the pool failed: as if it had run here
        # like rclpy's executors: wait (up to the timeout) until there is work, do one piece
        deadline = None if timeout_sec is None or timeout_sec < 0 else time.monotonic() + timeout_sec
        try:
            while True:
                if self._run_tasks() or wait_condition():
                    return
                if not self._ready:
                    left = None if deadline is None else max(0.0, deadline - time.monotonic())
                    self._wait(left)
                while self._ready:
                    kind, entity, node = self._ready.popleft()
                    if self._dispatch(kind, entity, node):
                        return
                if deadline is not None and time.monotonic() >= deadline:
                    return
        except ShutdownException:
            pass

    def _dispatch(self, kind: int, entity, node) -> bool:
        """Run the work of one ready entity; True if a callback ran (or was handed over)."""
        if kind == _SLOW:
            take = {"Timer": self._take_timer, "Subscription": self._take_subscription,
                    "Client": self._take_client, "Service": self._take_service,
                    "GuardCondition": self._take_guard_condition}.get(
                        type(entity).__name__, self._take_waitable)
            handler = self._make_handler(entity, node, take)
            handler()
            if handler.exception() is not None:
                raise handler.exception()
            return True
        group = entity.callback_group
        try:
            with entity.handle:
                if kind == _SUB:
                    got = entity.handle.take_message(entity.msg_type, entity.raw)
                    if got is None:
                        return False
                    args = ((got[0],) if entity._callback_type is entity.CallbackType.MessageOnly
                            else tuple(got))
                elif kind == _TIMER:
                    entity.handle.call_timer()
                    args = ()
                else:
                    request, header = entity.handle.service_take_request(entity.srv_type.Request)
                    if header is None:
                        return False
                    args = (request, header)
        except InvalidHandle:
            return False
        if isinstance(group, ReentrantCallbackGroup):
            self._submit(kind, entity, args)
        elif group.beginning_execution(entity):
            try:
                self._call(kind, entity, args)
            finally:
                group.ending_execution(entity)
        else:
            return False
        return True

    @staticmethod
    def _call(kind: int, entity, args) -> None:
        if kind == _SERVICE:
            request, header = args
            response = entity.callback(request, entity.srv_type.Response())
            entity.send_response(response, header)
        else:
            entity.callback(*args)

    def _submit(self, kind: int, entity, args) -> None:
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self._num_threads, thread_name_prefix="aqm-executor")
            pool = self._pool
        work = self._work_tracker

        def run() -> Any:
            with work:
                try:
                    self._call(kind, entity, args)
                except Exception as exc:
                    if self.context.ok() and not self._is_shutdown:
                        self._pool_error = exc
                        self.wake()
        pool.submit(run)

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        with self._shutdown_lock:
            if not self._is_shutdown:
                self._is_shutdown = True
                self._guard.trigger()
        # the spinning thread leaves its wait (woken above) before anything is destroyed
        locked = self._spin_lock.acquire(timeout=5.0 if timeout_sec is None or timeout_sec < 0
                                         else timeout_sec)
        try:
            done = super().shutdown(timeout_sec)
        finally:
            if locked:
                self._spin_lock.release()
        with self._pool_lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
        self._plan = None
        self._ready.clear()
        return done


#: the environment variable that selects rclpy's own executors instead of
#: :class:`LoopExecutor` (``AQM_EXECUTOR=rclpy``): the side by side of
#: ``bench/bench_loop.py`` (docs/performance.md)
EXECUTOR_ENV = "AQM_EXECUTOR"


def make_executor(*, context=None, reentrant: bool = False):
    """The executor of a node process or of the composed stack: :class:`LoopExecutor`,
    or with ``AQM_EXECUTOR=rclpy`` rclpy's ``SingleThreadedExecutor`` (``reentrant``:
    nodes with callbacks that wait for others, the tuner's: its ``MultiThreadedExecutor``
    with 4 threads, as before issue 19)."""
    kind = os.environ.get(EXECUTOR_ENV, "")
    if kind in ("", "loop"):
        return LoopExecutor(context=context)
    if kind == "rclpy":
        if reentrant:
            return MultiThreadedExecutor(num_threads=4, context=context)
        return SingleThreadedExecutor(context=context)
    raise ValueError(f"{EXECUTOR_ENV}={kind!r}: allowed 'loop' (the default) or 'rclpy'")
