"""A node of one's own, spun in a background thread, to talk to the stack's nodes (imports rclpy).

``aqm run``'s orchestration and the tests' probes both need the same thing: an
rclpy context on a given ``ROS_DOMAIN_ID``, a node in it, an executor spinning
it in a daemon thread (so the caller's thread stays free to wait, poll and
handle Ctrl-C), and calls to other nodes' parameter services and services
that wait with a timeout.  Parameters go through rclpy's own
:class:`rclpy.parameter_client.AsyncParameterClient` (one per remote node).

No node package imports this module; it lives in the shared kernel so that
``aqm_bringup`` and the tests use one implementation.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Mapping, Sequence

__all__ = ["BackgroundNode", "wait_future"]


def wait_future(future, timeout: float, interval: float = 0.005) -> bool:
    """Wait until ``future`` is done (another thread spins its node); False on timeout."""
    deadline = time.monotonic() + timeout
    while not future.done():
        if time.monotonic() > deadline:
            return False
        time.sleep(interval)
    return True


class BackgroundNode:
    """``node`` in a context of its own on ``domain_id``, spun in a daemon thread.

    ``signal_handlers=False`` leaves SIGINT to the caller (``aqm run`` turns it
    into KeyboardInterrupt in its main thread); ``args``: ROS arguments of the context
    (``["--ros-args", "--disable-stdout-logs"]``).  Use :meth:`close` (or ``with``).
    """

    def __init__(self, name: str, domain_id: int, *, namespace: str = "", signal_handlers: bool = True,
                 thread_name: str = "ros-spin", args: list[str] | None = None) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self._rclpy = rclpy
        self.context = rclpy.Context()
        options = SignalHandlerOptions.ALL if signal_handlers else SignalHandlerOptions.NO
        rclpy.init(args=None if args is None else ["aqm", *args], context=self.context,
                   domain_id=int(domain_id), signal_handler_options=options)
        self.node = rclpy.create_node(name, namespace=namespace or None, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._param_clients: dict[str, Any] = {}
        self._clients: dict[str, Any] = {}
        self._stop = False
        self._thread = threading.Thread(target=self._spin, name=thread_name, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                if self._stop or not self.context.ok():   # shut down while spinning
                    return
                raise

    # ------------------------------------------------------------ parameters
    def parameter_client(self, remote: str):
        """rclpy's AsyncParameterClient for node ``remote`` (one per node, kept)."""
        from rclpy.parameter_client import AsyncParameterClient

        client = self._param_clients.get(remote)
        if client is None:
            client = self._param_clients[remote] = AsyncParameterClient(self.node, remote)
        return client

    def _parameter_call(self, remote: str, what: str, call, timeout: float):
        client = self.parameter_client(remote)
        deadline = time.monotonic() + timeout
        if not client.wait_for_services(timeout_sec=timeout):
            raise TimeoutError(f"{remote}'s parameter services are not available within {timeout:g} s")
        future = call(client)
        if not wait_future(future, max(0.0, deadline - time.monotonic())):
            raise TimeoutError(f"{remote} did not answer {what} within {timeout:g} s")
        return future.result()

    def set_parameters(self, remote: str, values: Mapping[str, Any], atomically: bool = False,
                       timeout: float = 10.0) -> list:
        """Set ``values`` on ``remote``; the list of ``SetParametersResult`` (one when
        ``atomically``).  Raises TimeoutError when the node does not answer."""
        from rclpy.parameter import Parameter

        params = [Parameter(k, value=v) for k, v in values.items()]
        if atomically:
            res = self._parameter_call(remote, "set_parameters_atomically",
                                       lambda c: c.set_parameters_atomically(params), timeout)
            return [res.result]
        res = self._parameter_call(remote, "set_parameters", lambda c: c.set_parameters(params), timeout)
        return list(res.results)

    def get_parameters(self, remote: str, names: Sequence[str], timeout: float = 10.0) -> dict[str, Any]:
        """The values of ``names`` on ``remote`` as Python values (None: not set)."""
        from rclpy.parameter import parameter_value_to_python

        res = self._parameter_call(remote, "get_parameters",
                                   lambda c: c.get_parameters(list(names)), timeout)
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}

    # -------------------------------------------------------------- services
    def call(self, srv_type, name: str, request, timeout: float = 10.0):
        """Call service ``name`` and wait for the answer (one client per name, kept);
        raises TimeoutError."""
        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self.node.create_client(srv_type, name)
        deadline = time.monotonic() + timeout
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {name} not available within {timeout:g} s")
        future = client.call_async(request)
        if not wait_future(future, max(0.0, deadline - time.monotonic())):
            raise TimeoutError(f"service {name} did not answer within {timeout:g} s")
        return future.result()

    def close(self) -> None:
        """Stop the thread, destroy the node, shut the context down (idempotent)."""
        if self._stop:
            return
        self._stop = True
        self._thread.join(2)
        self.executor.shutdown()
        self.node.destroy_node()
        if self.context.ok():
            self._rclpy.shutdown(context=self.context)

    def __enter__(self) -> "BackgroundNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
