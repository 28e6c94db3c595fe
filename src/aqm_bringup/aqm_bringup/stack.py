"""The three nodes in one process on one executor: ``aqm_stack`` and ``aqm run --single-process``.

A ROS 2 component container composes C++ nodes in one process; this composes
the stack's Python nodes the same way, unchanged: :class:`ControllerNode`,
:class:`TunerNode` and :class:`PlantNode` are built with rclpy's node options
(``context``, ``cli_args``) in one context, so one DDS participant, and spun by
one :class:`aqm_common.executor.LoopExecutor` (the tuner's reentrant callbacks,
its ``~/retune`` that waits for its push, run in the executor's pool; every other
callback in the spinning thread).  The loop's messages still go through the
middleware, so every topic looks the same from outside, is recorded the same
and a lockstep run gives the same trajectory bit for bit; what goes away is
two of three processes (their start-up and their discovery) and the
scheduling between them.

    ros2 run aqm_bringup aqm_stack --ros-args --params-file config/paper_example.yaml
    aqm_stack --ros-args -r __ns:=/router1 -r /clock:=clock --params-file config/paper_example.yaml

The ``--ros-args`` are each node's, as they are for one node's process: a parameter
file's sections pick their node (``/**/aqm_plant``), a ``-p name:=value`` applies to
every node that has the parameter (the others warn that they have no such parameter;
set one node's value in a file section instead).  The process ends when the plant
reaches its ``duration`` (exit status 0), or at SIGINT/SIGTERM.

:func:`make_nodes` builds the three nodes of one loop with node-specific
arguments; ``aqm run --single-process`` (:mod:`aqm_bringup.orchestrate`) uses it
for each of its loops, in its own context.
"""

from __future__ import annotations

import importlib
from typing import Any, Mapping, Sequence

from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
from aqm_common.rosenv import ros_args

__all__ = ["NODE_CLASSES", "ORDER", "node_class", "make_node", "main"]

#: node name -> "module:class" of the node (imported when it is made)
NODE_CLASSES = {
    CONTROLLER_NODE: "aqm_pid_controller.node:ControllerNode",
    TUNER_NODE: "aqm_tuner.node:TunerNode",
    PLANT_NODE: "aqm_plant.node:PlantNode",
}
#: the order the nodes are made in (``aqm run``'s: the plant, which waits for a
#: controller, last)
ORDER = (CONTROLLER_NODE, TUNER_NODE, PLANT_NODE)


def node_class(name: str):
    """The class of the stack's node ``name``."""
    module, _, cls = NODE_CLASSES[name].partition(":")
    return getattr(importlib.import_module(module), cls)


def make_node(name: str, context=None, *, params: Mapping[str, Any] | None = None,
              params_files: Sequence[str] = (), remaps: Mapping[str, str] | None = None):
    """The node ``name`` in ``context`` with the arguments its process would get
    (``--ros-args --params-file ... -p ... -r ...``), as node-specific arguments."""
    cli = ros_args(params, params_files, remaps)
    kwargs = {"cli_args": cli} if len(cli) > 1 else {}
    if context is not None:
        kwargs["context"] = context
    return node_class(name)(**kwargs)


def main(args: list[str] | None = None) -> int:
    """Entry point of ``aqm_stack``: the three nodes on one executor, with this command
    line's ``--ros-args``."""
    from aqm_common.executor import make_executor
    from aqm_common.ros import run_node

    return run_node(lambda: [node_class(name)() for name in ORDER], args,
                    executor_factory=lambda: make_executor(reentrant=True))


if __name__ == "__main__":
    raise SystemExit(main())
