"""aqm_common.executor.LoopExecutor: what rclpy's executors do, with a kept wait set.

One process, one context, one or two nodes: subscriptions, timers, services,
clients and their futures' done callbacks, entities made and destroyed while it
spins, a reentrant callback that blocks while the others go on, a failing callback,
shutdown from another thread.
"""

import threading
import time

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")
from rclpy.callback_groups import ReentrantCallbackGroup  # noqa: E402
from std_msgs.msg import Int32  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from aqm_common.executor import LoopExecutor  # noqa: E402
from rosutil import wait_until  # noqa: E402


@pytest.fixture
def context(ros_env):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    yield ctx
    if ctx.ok():
        rclpy.shutdown(context=ctx)


@pytest.fixture
def spun(context):
    """(executor, node, start): the node on a LoopExecutor spun in a thread by start()."""
    node = rclpy.create_node("exec_probe", context=context)
    ex = LoopExecutor(context=context)
    ex.add_node(node)
    errors = []

    def spin():
        try:
            ex.spin()
        except BaseException as exc:   # noqa: BLE001 - reported by the test
            errors.append(exc)
    thread = threading.Thread(target=spin, daemon=True)
    yield ex, node, thread.start, errors
    ex.shutdown()
    thread.join(5)
    node.destroy_node()


def test_subscription_timer_service_and_client(spun):
    ex, node, start, errors = spun
    got, ticks, answered = [], [], []
    pub = node.create_publisher(Int32, "numbers", 1000)
    node.create_subscription(Int32, "numbers", lambda m: got.append(m.data), 1000)
    node.create_timer(0.01, lambda: ticks.append(1))

    def serve(request, response):
        response.success, response.message = True, "served"
        return response
    node.create_service(Trigger, "serve", serve)
    client = node.create_client(Trigger, "serve")
    start()
    assert wait_until(lambda: pub.get_subscription_count() == 1, 10)
    for i in range(200):
        pub.publish(Int32(data=i))
    assert wait_until(lambda: len(got) == 200, 10) and got == list(range(200))
    assert wait_until(lambda: len(ticks) >= 5, 10)
    assert client.wait_for_service(10)
    future = client.call_async(Trigger.Request())
    future.add_done_callback(lambda f: answered.append(f.result().message))   # a task of the executor
    assert wait_until(lambda: answered == ["served"], 10), answered
    assert not errors


def test_entities_made_and_destroyed_while_spinning(spun):
    ex, node, start, errors = spun
    pub = node.create_publisher(Int32, "once", 100)
    first, later = [], []
    holder = {}

    def once(m):
        first.append(m.data)
        node.destroy_subscription(holder["sub"])     # from its own callback
    holder["sub"] = node.create_subscription(Int32, "once", once, 100)
    start()
    assert wait_until(lambda: pub.get_subscription_count() == 1, 10)
    for i in range(5):
        pub.publish(Int32(data=i))
    assert wait_until(lambda: first, 10)
    time.sleep(0.3)
    assert len(first) == 1, "a destroyed subscription's callback ran"
    node.create_subscription(Int32, "once", lambda m: later.append(m.data), 100)   # another thread
    assert wait_until(lambda: pub.get_subscription_count() == 1, 10)
    pub.publish(Int32(data=42))
    assert wait_until(lambda: later == [42], 10), later
    assert not errors


def test_a_blocking_reentrant_callback_does_not_stop_the_others(spun):
    ex, node, start, errors = spun
    release = threading.Event()
    got = []

    def slow(request, response):
        release.wait(10)           # like the tuner's ~/retune waiting for its push
        response.success = True
        return response
    node.create_service(Trigger, "slow", slow, callback_group=ReentrantCallbackGroup())
    pub = node.create_publisher(Int32, "fast", 100)
    node.create_subscription(Int32, "fast", lambda m: got.append(m.data), 100)
    client = node.create_client(Trigger, "slow")
    start()
    assert client.wait_for_service(10)
    future = client.call_async(Trigger.Request())
    time.sleep(0.2)                 # the service callback is now waiting in the pool
    for i in range(50):
        pub.publish(Int32(data=i))
    assert wait_until(lambda: len(got) == 50, 10), "the loop stopped behind a waiting callback"
    assert not future.done()
    release.set()
    assert wait_until(future.done, 10) and future.result().success
    assert not errors


def test_a_failing_callback_ends_spin_with_its_exception(spun):
    ex, node, start, errors = spun
    pub = node.create_publisher(Int32, "boom", 10)

    def boom(m):
        raise RuntimeError(f"callback failed on {m.data}")
    node.create_subscription(Int32, "boom", boom, 10)
    start()
    assert wait_until(lambda: pub.get_subscription_count() == 1, 10)
    pub.publish(Int32(data=7))
    assert wait_until(lambda: errors, 10)
    assert isinstance(errors[0], RuntimeError) and "on 7" in str(errors[0])


def test_services_and_new_entities_while_a_stream_keeps_it_busy(spun):
    """The services are in one wait of every SERVICES_PERIOD while the loop's traffic keeps the
    executor busy: each request is answered within a second while the stream goes on, and a
    subscription made from another thread meanwhile gets its messages (the plan is checked
    after the executor's wake)."""
    ex, node, start, errors = spun
    pub = node.create_publisher(Int32, "stream", 1000)
    got, later = [], []
    node.create_subscription(Int32, "stream", lambda m: got.append(m.data), 1000)
    node.create_service(Trigger, "ask", lambda req, res: setattr(res, "success", True) or res)
    client = node.create_client(Trigger, "ask")
    start()
    assert client.wait_for_service(10) and wait_until(lambda: pub.get_subscription_count() == 1, 10)
    stop = threading.Event()

    def stream():
        i = 0
        while not stop.is_set():
            pub.publish(Int32(data=i))
            i += 1
            time.sleep(0.0005)
    feeder = threading.Thread(target=stream, daemon=True)
    feeder.start()
    try:
        for _ in range(10):
            before = len(got)
            future = client.call_async(Trigger.Request())
            assert wait_until(future.done, 1.0), "a service request was not answered within 1 s"
            assert future.result().success and len(got) > before
        node.create_subscription(Int32, "stream", lambda m: later.append(m.data), 1000)
        assert wait_until(lambda: len(later) > 10, 10), "a subscription made while busy got nothing"
    finally:
        stop.set()
        feeder.join(5)
    assert not errors


def busy_spin(context, name: str):
    """(executor, node, thread, ended): a node with a 1 ms timer (the executor stays busy)
    spun in a thread; ``ended`` gets how spin ended ("returned", or "external" for rclpy's
    ExternalShutdownException)."""
    from rclpy.executors import ExternalShutdownException

    node = rclpy.create_node(name, context=context)
    node.create_timer(0.001, lambda: None)
    ex = LoopExecutor(context=context)
    ex.add_node(node)
    ended = []

    def spin():
        try:
            ex.spin()
            ended.append("returned")
        except ExternalShutdownException:
            ended.append("external")
    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    time.sleep(0.2)
    return ex, node, thread, ended


def test_the_context_shut_down_ends_spin(context):
    """A context shut down elsewhere wakes the executor: spin ends (as rclpy's, with
    ExternalShutdownException or by returning), also while a timer keeps it busy."""
    ex, _node, thread, ended = busy_spin(context, "exec_ctx")
    rclpy.shutdown(context=context)
    thread.join(5)
    assert not thread.is_alive() and ended
    ex.shutdown()


@pytest.mark.parametrize("signal_first", [True, False], ids=["after-the-signal-guard", "no-wake"])
def test_a_context_shut_down_without_a_wake_ends_spin(context, signal_first):
    """What rclpy's signal handler does on SIGINT/SIGTERM (signal_handler.cpp, Jazzy): it
    triggers the executors' signal guard conditions and then shuts the contexts down at the
    rcl level, which calls no on_shutdown callback, so nothing wakes the executor after the
    shutdown. Before the fix a node's executor that had taken the guard's wake while the
    context was still valid spun on (a SIGTERMed tuner was still spinning 10 s later, 2 of
    101 stops, bench/bench_kill.py). Reproduced: the guard (or nothing), a wait that sees
    the context valid, then the rcl-level shutdown; spin must end, with a timer keeping
    the executor busy."""
    ex, node, thread, ended = busy_spin(context, "exec_signal")
    if signal_first:
        ex._sigint_gc.trigger()
        time.sleep(0.1)           # the executor takes the wake; the context is still valid
    context.handle.shutdown()     # rclpy::shutdown_contexts: rcl_shutdown, no callbacks
    thread.join(5)
    assert not thread.is_alive() and ended
    ex.shutdown()
    node.destroy_node()


def test_shutdown_from_another_thread_ends_spin(context):
    node = rclpy.create_node("exec_stop", context=context)
    node.create_timer(0.005, lambda: None)
    ex = LoopExecutor(context=context)
    ex.add_node(node)
    thread = threading.Thread(target=ex.spin, daemon=True)
    thread.start()
    time.sleep(0.2)
    assert ex.shutdown(timeout_sec=5)
    thread.join(5)
    assert not thread.is_alive()
    node.destroy_node()


def test_spin_once_waits_for_work_until_its_timeout(context):
    node = rclpy.create_node("exec_once", context=context)
    ex = LoopExecutor(context=context)
    ex.add_node(node)          # (wakes the executor: no work, so spin_once waits on)
    t = time.monotonic()
    ex.spin_once(timeout_sec=0.2)
    assert 0.15 <= time.monotonic() - t < 5
    ticks = []
    node.create_timer(0.05, lambda: ticks.append(1))
    t = time.monotonic()
    ex.spin_once(timeout_sec=5.0)
    assert ticks == [1] and time.monotonic() - t < 2
    ex.shutdown()
    node.destroy_node()


def test_make_executor_default_and_rclpy(context, monkeypatch):
    """``AQM_EXECUTOR`` (the benchmark's side by side): LoopExecutor unless it says
    ``rclpy``; a value that is neither is refused by name."""
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

    from aqm_common.executor import EXECUTOR_ENV, make_executor

    monkeypatch.delenv(EXECUTOR_ENV, raising=False)
    assert type(make_executor(context=context)) is LoopExecutor
    assert type(make_executor(context=context, reentrant=True)) is LoopExecutor
    monkeypatch.setenv(EXECUTOR_ENV, "rclpy")
    assert type(make_executor(context=context)) is SingleThreadedExecutor
    assert type(make_executor(context=context, reentrant=True)) is MultiThreadedExecutor
    monkeypatch.setenv(EXECUTOR_ENV, "events")
    with pytest.raises(ValueError, match="AQM_EXECUTOR='events'.*'loop'.*'rclpy'"):
        make_executor(context=context)


def test_every_node_process_takes_make_executors_choice(monkeypatch):
    """The three node processes' executors come from ``make_executor`` (LoopExecutor; the
    tuner's with its pool for the reentrant ~/retune; the plant and the controller take
    run_node's default, which is make_executor): the tuner once ran rclpy's
    MultiThreadedExecutor whatever AQM_EXECUTOR said, 0.75 ms of CPU per loop step."""
    import aqm_pid_controller.node as controller
    import aqm_plant.node as plant
    import aqm_tuner.node as tuner

    for module, want in ((tuner, {"reentrant": True}), (controller, {}), (plant, {})):
        got = {}
        if hasattr(module, "make_executor"):
            monkeypatch.setattr(module, "make_executor", lambda **kw: kw)
        monkeypatch.setattr(module, "run_node", lambda *a, executor_factory=None, **kw:
                            got.setdefault("executor", executor_factory() if executor_factory else {}))
        module.main([])
        assert got["executor"] == want, module.__name__
