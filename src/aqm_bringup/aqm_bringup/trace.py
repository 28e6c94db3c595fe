"""A closed-loop run as per-sample columns, from the in-process loop or a recording.

One row per queue sample k (time t_k):

- ``t`` [s], ``q`` [packets]: the sample;
- ``p``: the controller's answer to sample k, in force from t_k on;
- the plant's telemetry at t_k (``W``, ``R``, ``p_applied``, ``utilisation``, ...;
  its ``p``, the p in force up to t_k, becomes ``p_plant``);
- ``ctl.<key>``: the controller's state after sample k (``ctl.kp``, ``ctl.u_i``, ...).

:func:`trace_from_mcap` builds the same columns from an ``aqm run`` recording
(joined on the sample stamps), so a ROS run and ``aqm simulate`` compare column
by column.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from aqm_common.interfaces import (CONTROLLER_NODE, CONTROLLER_STATE_TOPIC, MARK_TOPIC,
                                   NETWORK_ESTIMATE_TOPIC, PLANT_NODE, PLANT_TELEMETRY_TOPIC, QUEUE_TOPIC,
                                   TUNER_NODE, TUNING_RESULT_TOPIC, clock_topic, diagnostic_values,
                                   resolve_topic)
from aqm_common.timeutil import ns_to_sec


@dataclass
class Trace:
    """Columns of equal length, one entry per sample."""

    columns: dict[str, np.ndarray]
    #: the designs seen during the run: (time [s] it was first seen, the design as
    #: ``DesignResult.to_dict()`` gives it: the same object ``aqm simulate --json`` prints)
    designs: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    #: per-topic message counts (recordings only)
    counts: dict[str, int] = field(default_factory=dict)
    #: why each design of :attr:`designs` was made (the tuner's request: ``start-up``,
    #: ``parameter change N=40.0``, ``adaptive retune (band) for the estimated network ...``)
    whys: list[str] = field(default_factory=list)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    def __len__(self) -> int:
        return len(self.columns["t"])


def rows_to_columns(rows: Iterable[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Rows (dicts) to numeric columns; a key missing from a row gives NaN there."""
    rows = list(rows)
    keys: dict[str, None] = {}
    for r in rows:
        for k, v in r.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                keys.setdefault(k)
    return {k: np.array([float(r.get(k, math.nan)) if isinstance(r.get(k, math.nan), (int, float))
                         else math.nan for r in rows]) for k in keys}


def sample_row(t_ns: int, plant_sample: Mapping[str, Any], p: float,
               controller_state: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One trace row from the plant's sample at ``t_ns``, the answer ``p`` and the controller state."""
    row = {("p_plant" if k == "p" else k): v for k, v in plant_sample.items()}
    row["t"] = ns_to_sec(t_ns)
    row["p"] = p
    for k, v in (controller_state or {}).items():
        row[f"ctl.{k}"] = v
    return row


def trace_from_mcap(path, namespace: str = "") -> Trace:
    """Read an ``aqm run`` recording into a :class:`Trace` (rows = recorded queue samples).

    When the plant's telemetry was recorded, the rows are the queue samples whose
    stamp has telemetry or an answer, with the telemetry's q where there is one:
    messages of another publisher on ``queue_length`` (strays, which the controller
    does not answer) are not rows.  With the telemetry decimated
    (``telemetry_decimation``) the telemetry columns are NaN between its samples.

    ``namespace`` is the loop's (``/router1``: its topics and its ``/router1/clock``).
    ``Trace.designs`` holds every design the tuner published during the run, in order.
    """
    from aqm_tuner.push import design_from_result

    from .recorder import read_mcap

    def stamp(msg) -> int:
        return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)

    t_queue = resolve_topic(QUEUE_TOPIC, PLANT_NODE, namespace)
    t_mark = resolve_topic(MARK_TOPIC, CONTROLLER_NODE, namespace)
    t_tel = resolve_topic(PLANT_TELEMETRY_TOPIC, PLANT_NODE, namespace)
    t_state = resolve_topic(CONTROLLER_STATE_TOPIC, CONTROLLER_NODE, namespace)
    t_result = resolve_topic(TUNING_RESULT_TOPIC, TUNER_NODE, namespace)
    t_clock = clock_topic(namespace)
    t_estimate = resolve_topic(NETWORK_ESTIMATE_TOPIC, TUNER_NODE, namespace)
    estimates: dict[int, dict] = {}
    whys: list[str] = []
    queue: dict[int, float] = {}
    order: list[int] = []
    marks: dict[int, float] = {}
    tel: dict[int, dict] = {}
    state: dict[int, dict] = {}
    designs: list[tuple[float, dict]] = []
    generations: set = set()
    counts: dict[str, int] = {}
    last_clock = math.nan
    #: where each stamp's queue messages came in the log: [(position, q)], the first first
    queue_at: dict[int, list[tuple[int, float]]] = {}
    for i, (topic, _log_ns, msg) in enumerate(read_mcap(path)):
        counts[topic] = counts.get(topic, 0) + 1
        if topic == t_clock:
            last_clock = ns_to_sec(int(msg.clock.sec) * 1_000_000_000 + int(msg.clock.nanosec))
        elif topic == t_queue:
            k = stamp(msg)
            if k not in queue:
                order.append(k)
            queue_at.setdefault(k, []).append((i, float(msg.point.x)))
            queue[k] = float(msg.point.x)
        elif topic == t_mark:
            marks[stamp(msg)] = float(msg.point.x)
        elif topic == t_tel:
            tel[stamp(msg)] = diagnostic_values(msg)
        elif topic == t_state:
            state[stamp(msg)] = diagnostic_values(msg)
        elif topic == t_result:
            # the tuner publishes each generation while it designs, when designed and
            # when its push is confirmed: one entry per designed generation, first time seen
            v = diagnostic_values(msg)
            design = design_from_result(v)
            if design is not None and v.get("generation") not in generations:
                generations.add(v.get("generation"))
                designs.append((last_clock, design))
                whys.append(str(v.get("why", "")))
        elif topic == t_estimate:
            estimates[stamp(msg)] = diagnostic_values(msg)
    # the rows in the plant's order: a stamp seen more than once on the topic (a stray stamped
    # like one of the plant's samples, before or after it) is placed where the message with the
    # plant's q (its telemetry's) came, else where the first came
    def place(k: int) -> int:
        seen = queue_at[k]
        q_plant = tel.get(k, {}).get("q")
        if len(seen) > 1 and q_plant is not None:
            return next((i for i, q in seen if q == q_plant), seen[0][0])
        return seen[0][0]

    order.sort(key=place)
    rows = []
    for k in order:
        if tel and k not in tel and k not in marks:
            continue     # not a sample of the plant (another publisher on the topic: a stray)
        row = sample_row(k, tel.get(k, {}), marks.get(k, math.nan), state.get(k))
        for key, value in estimates.get(k, {}).items():     # the tuner's estimate at this sample
            row["est." + key] = value
        # the plant's q (a stray with the stamp of one of its samples cannot replace it)
        row["q"] = tel[k]["q"] if "q" in tel.get(k, {}) else queue[k]
        rows.append(row)
    return Trace(rows_to_columns(rows), designs, counts, whys)
