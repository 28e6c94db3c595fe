"""One entry point for every control law: ``make_law(values) -> Law``.

Pure Python (no rclpy).  The node and ``aqm simulate`` use a law the same way::

    from aqm_common.timeutil import ns_to_sec
    from aqm_pid_controller.registry import make_law

    law = make_law({"kp": 3.845e-3, "ki": 1.48e-3, "kd": 2.091e-3, "q_ref": 100.0})
    for t_ns, q, sojourn, served in samples:   # (PIE's estimators use the last two)
        p = law.update(ns_to_sec(t_ns), q, sojourn, served)

so that both compute bit-identical p from the same samples.
"""

from __future__ import annotations

from typing import Any, Mapping

from aqm_common.params import resolve

from .baselines import PIE, RED, HollotPI
from .law import Law
from .params import SPECS
from .pid import PID

__all__ = ["make_law", "LAW_CLASSES"]

#: ``law`` parameter value -> class
LAW_CLASSES: dict[str, type[Law]] = {cls.name: cls for cls in (PID, HollotPI, PIE, RED)}


def make_law(values: Mapping[str, Any] | None = None) -> Law:
    """The law named by ``values['law']`` (default ``'pid'``), configured with ``values``.

    ``values`` are parameter names of :data:`aqm_pid_controller.params.SPECS`
    (missing ones take their defaults; ``use_sim_time`` is ignored).  Raises
    :class:`aqm_common.params.ParameterError` naming the refused value.
    """
    resolved = resolve(SPECS, values)
    return LAW_CLASSES[resolved["law"]](resolved)
