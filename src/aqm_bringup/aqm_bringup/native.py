"""The native reference: ns-3's own PIE and RED queue discs on the packet plant's network.

The project's PIE and RED run in the controller and reach the router through p (and
RED's marking code, docs/controller.md).  To check that they are the AQMs their
reference implementation runs, the same network (:mod:`aqm_plant.packet`: the same
senders, links, buffer, TCP and seeds) is built with ns-3's ``PieQueueDisc`` or
``RedQueueDisc`` as the bottleneck's queue disc instead, configured from the
controller's own parameters (:func:`native_disc`), and run without a controller
(:func:`native_loop`); ``aqm validate`` summarises both alike (its ``native`` model).

What maps to what, and what cannot (``ValueError`` naming the parameter):

PIE (``ns3::PieQueueDisc``, ns-3 3.44)
    ``pie.target`` -> QueueDelayReference, ``pie.t_update`` -> Tupdate, ``pie.alpha``,
    ``pie.beta`` -> A, B, ``pie.max_burst`` -> MaxBurstAllowance,
    ``pie.cap_drop_adjustment`` -> UseCapDropAdjustment, ``pie.qdelay_estimator``:
    ``sojourn`` -> UseDequeueRateEstimator false (ns-3's default: the sojourn time of
    the packet it dequeues), ``dequeue_rate`` -> true with DequeueThreshold =
    ``pie.dq_threshold`` x packet_size bytes (ns-3 averages with weight 0.5:
    ``pie.dq_weight`` must be 0.5); ``capacity`` (q/C) has no ns-3 counterpart.  The
    plant's ``packet_ecn`` -> UseEcn and ``packet_drop_above`` -> MarkEcnThreshold
    (above it PIE drops even ECN-capable packets).  Derandomization off and
    ActiveThreshold unset (ns-3's defaults; the project's PIE has neither).
RED (``ns3::RedQueueDisc``)
    ``red.min_th``, ``red.max_th`` -> MinTh, MaxTh (packets), ``red.w_q`` -> QW,
    ``red.max_p`` -> LInterm = 1/max_p, ``red.gentle`` -> Gentle, ``red.spacing``:
    ``wait`` -> Wait true (ns-3's default), ``count`` -> Wait false (``none`` has no
    counterpart); UseEcn from the plant, UseHardDrop false (above max_th the project's
    router marks ECN-capable packets, as ns-3 does with UseHardDrop false);
    MeanPktSize = packet_size and LinkBandwidth = C x 8 x packet_size bit/s, so that
    RED's idle-time rule counts 1/C per packet as the project's RED does.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

__all__ = ["NATIVE_LAWS", "native_disc", "native_loop"]

#: the laws that have a native ns-3 counterpart
NATIVE_LAWS = ("pie", "red")
#: ns-3's PieQueueDisc's weight of a new dequeue-rate measurement (pie-queue-disc.cc)
NS3_DQ_WEIGHT = 0.5


def _seconds(x: float) -> str:
    return f"{float(x)!r}s"


def native_disc(controller: Mapping[str, Any], plant: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    """ns-3's queue disc and attributes for the controller's law (see the module docstring).

    ``controller`` and ``plant`` are complete value sets of the two nodes.  Raises
    ``ValueError`` for a law or setting ns-3 has no counterpart of.
    """
    law = controller["law"]
    ecn = bool(plant["packet_ecn"])
    if law == "pie":
        est = controller["pie.qdelay_estimator"]
        if est == "capacity":
            raise ValueError("pie.qdelay_estimator = 'capacity' (q/C) has no ns-3 counterpart: "
                             "ns-3's PieQueueDisc measures sojourn times or the dequeue rate")
        if est == "dequeue_rate" and controller["pie.dq_weight"] != NS3_DQ_WEIGHT:
            raise ValueError(f"pie.dq_weight = {controller['pie.dq_weight']!r}: ns-3's PieQueueDisc "
                             f"averages the dequeue rate with weight {NS3_DQ_WEIGHT}")
        attrs: dict[str, Any] = {
            "QueueDelayReference": _seconds(controller["pie.target"]),
            "Tupdate": _seconds(controller["pie.t_update"]),
            "A": float(controller["pie.alpha"]), "B": float(controller["pie.beta"]),
            "MaxBurstAllowance": _seconds(controller["pie.max_burst"]),
            "UseCapDropAdjustment": bool(controller["pie.cap_drop_adjustment"]),
            "UseDequeueRateEstimator": est == "dequeue_rate",
            "DequeueThreshold": int(round(controller["pie.dq_threshold"] * plant["packet_size"])),
            "UseEcn": ecn, "MarkEcnThreshold": float(plant["packet_drop_above"]),
            "UseDerandomization": False,
        }
        return "ns3::PieQueueDisc", attrs
    if law == "red":
        spacing = controller["red.spacing"]
        if spacing == "none":
            raise ValueError("red.spacing = 'none' (independent marks with p_b) has no ns-3 counterpart: "
                             "ns-3's RedQueueDisc spaces its marks by count or wait")
        if not controller["red.max_p"] > 0:
            raise ValueError(f"red.max_p = {controller['red.max_p']!r}: ns-3's RedQueueDisc needs "
                             "max_p > 0 (its LInterm is 1/max_p)")
        size = int(plant["packet_size"])
        attrs = {
            "MinTh": float(controller["red.min_th"]), "MaxTh": float(controller["red.max_th"]),
            "QW": float(controller["red.w_q"]),
            "LInterm": 1.0 / controller["red.max_p"],
            "Gentle": bool(controller["red.gentle"]), "Wait": spacing == "wait",
            "UseEcn": ecn, "UseHardDrop": False, "MeanPktSize": size,
            "LinkBandwidth": f"{int(round(float(plant['C']) * 8 * size))}bps",
        }
        return "ns3::RedQueueDisc", attrs
    raise ValueError(f"law = {law!r} has no native ns-3 queue disc (only {', '.join(NATIVE_LAWS)})")


def native_loop(plant: Mapping[str, Any], controller: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The packet plant run with ns-3's own queue disc for the controller's law, no controller.

    The columns of :func:`aqm_bringup.loop_cells.plant_loop` (the telemetry, ``p_plant``
    and ``p``, here NaN: ns-3's queue discs keep their probability to themselves).
    """
    from aqm_plant.simulator import PlantSimulator

    duration = float(plant["duration"])
    if duration <= 0:
        raise ValueError("aqm_plant.duration = 0 (run forever) cannot be swept: give a duration > 0 s")
    if plant["model"] != "packet":
        raise ValueError(f"the native reference runs on model = packet, not {plant['model']!r}")
    from aqm_common.params import resolve
    from aqm_pid_controller.params import SPECS
    from aqm_plant.params import PLANT_PARAMS

    disc = native_disc(resolve(SPECS, controller), resolve(PLANT_PARAMS, plant))
    sim = PlantSimulator(plant, native=disc)
    cols = sim.run(-(-sim.duration_ns // sim.sample_period_ns))
    cols["p_plant"] = cols.pop("p")
    cols["p"] = np.full(len(cols["t"]), math.nan)
    return cols

