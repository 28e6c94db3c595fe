"""PlantProtocol: every transition of the plant's loop protocol, without ROS and without sleeps.

The wall clock is the ``now`` argument of each call; the node's side (publishers,
graph queries, parameters, logger) is a recording :class:`FakeIO`.
"""

from __future__ import annotations

import math

import pytest

from aqm_plant.protocol import (CATCH_UP, MIN_TICK, POLL, RESYNC, SETTLE, WARN_INTERVAL, Held, Phase,
                                PlantProtocol)
from aqm_plant.simulator import PlantSimulator

T_NS = 10_000_000    # the default sample period [ns]
T = 0.01


class FakeIO:
    """The node's side: records what the protocol publishes and asks for."""

    def __init__(self, matched: bool = True) -> None:
        self.matched = matched
        self.published: list[tuple[int, dict]] = []
        self.logs: list[tuple[str, str]] = []
        self.pauses = 0
        self.summary: str | None = None
        self.protocol: PlantProtocol | None = None

    def publish_sample(self, t_ns, sample):
        self.published.append((t_ns, dict(sample)))

    def controller_matched(self):
        return self.matched

    def pause_by_itself(self):
        # what the node does: set the parameters, which come back as set_paused/set_pause_at
        self.pauses += 1
        self.protocol.set_pause_at(0.0)
        self.protocol.set_paused(True, 0.0)

    def finish(self, summary):
        self.summary = summary

    def log(self, level, text):
        self.logs.append((level, text))

    @property
    def stamps(self) -> list[int]:
        return [t for t, _ in self.published]

    def text(self) -> str:
        return "\n".join(t for _, t in self.logs)


def make(values=None, *, rtf=0.0, timeout=1.0, wait=0.0, paused=False, pause_at=0.0,
         matched=True):
    sim = PlantSimulator(dict(values or {}, real_time_factor=rtf))
    io = FakeIO(matched)
    proto = PlantProtocol(sim, io, real_time_factor=rtf, lockstep_timeout=timeout,
                          wait_for_controller=wait, paused=paused, pause_at=pause_at,
                          controller="a subscriber on 'queue_length' and a publisher on "
                                     "'mark_probability'")
    io.protocol = proto
    return proto, io, sim


# -- start-up --------------------------------------------------------------------------
def test_nothing_happens_before_start():
    proto, io, _ = make(wait=5.0)
    assert proto.phase is Phase.NEW
    proto.tick(100.0)
    assert io.published == [] and io.logs == []


def test_without_wait_sample_0_is_published_at_start():
    proto, io, _ = make()
    proto.start(0.0)
    assert proto.phase is Phase.RUNNING and io.stamps == [0]
    assert proto.awaiting_ns == 0
    assert io.published[0][1]["samples"] == 1.0


@pytest.mark.parametrize("rtf", [0.0, 1.0])
def test_waits_for_the_controller_then_settles(rtf):
    proto, io, _ = make(rtf=rtf, wait=10.0, matched=False)
    proto.start(0.0)
    assert proto.phase is Phase.WAITING
    assert "waiting up to 10 s for a controller: a subscriber on 'queue_length'" in io.text()
    proto.tick(3.0)
    assert io.published == []
    io.matched = True
    proto.tick(3.02)
    assert proto.phase is Phase.SETTLING and "controller found after 3.02 s" in io.text()
    proto.tick(3.02 + SETTLE / 2)
    assert io.published == []
    proto.tick(3.02 + SETTLE)
    assert proto.phase is Phase.RUNNING and io.stamps == [0]


def test_controller_already_there_is_found_at_start():
    proto, io, _ = make(wait=10.0, matched=True)
    proto.start(0.0)
    assert proto.phase is Phase.SETTLING
    proto.tick(SETTLE)
    assert io.stamps == [0]


@pytest.mark.parametrize("rtf, consequence", [(0.0, "counts as a miss"), (1.0, "p stays at 0")])
def test_no_controller_starts_anyway(rtf, consequence):
    proto, io, _ = make(rtf=rtf, wait=2.0, matched=False)
    proto.start(0.0)
    proto.tick(1.99)
    assert io.published == []
    proto.tick(2.0)
    level, text = io.logs[-1]
    assert level == "warning" and "no controller after 2.0 s; starting anyway" in text
    assert consequence in text
    assert io.stamps == [0]


def test_paused_at_start_up_holds_sample_0_until_resumed():
    proto, io, _ = make(wait=1.0, paused=True)
    proto.start(0.0)
    proto.tick(SETTLE)
    assert proto.phase is Phase.RUNNING and proto.held is Held.PUBLISH and io.published == []
    assert "sample 0 waits until `paused` is set false" in io.text()
    proto.tick(50.0)
    assert io.published == []
    proto.set_paused(False, 60.0)
    assert io.stamps == [0] and proto.awaiting_ns == 0
    assert "resumed at t = 0 s" in io.text()


def test_resumed_during_the_wait_starts_when_the_controller_is_found():
    proto, io, _ = make(wait=5.0, paused=True, matched=False)
    proto.start(0.0)
    proto.set_paused(False, 0.5)
    assert io.published == []
    io.matched = True
    proto.tick(1.0)
    proto.tick(1.0 + SETTLE)
    assert io.stamps == [0]


# -- lockstep ----------------------------------------------------------------------------
def test_answer_with_the_awaited_stamp_advances_with_that_p():
    proto, io, sim = make()
    proto.start(0.0)
    proto.on_answer(0, 0.25, 0.001)
    assert io.stamps == [0, T_NS] and proto.awaiting_ns == T_NS
    assert sim.sample()["p"] == 0.25 and io.published[1][1]["p"] == 0.25


def test_answer_with_another_stamp_updates_p_but_does_not_release():
    proto, io, sim = make()
    proto.start(0.0)
    proto.on_answer(999 * T_NS, 0.3, 0.001)
    assert io.stamps == [0] and proto.late_answers == 1 and sim.sample()["p"] == 0.3
    proto.on_answer(0, 0.4, 0.002)
    assert io.stamps == [0, T_NS]
    assert io.published[1][1]["late_answers"] == 1.0


def test_answers_while_not_waiting_are_applied_not_counted():
    proto, io, sim = make(wait=5.0, matched=False)
    proto.start(0.0)
    proto.on_answer(0, 0.7, 0.1)
    assert sim.sample()["p"] == 0.7 and proto.late_answers == 0


def test_timeout_counts_a_miss_and_goes_on_with_the_last_p():
    proto, io, sim = make(timeout=0.5)
    proto.start(0.0)
    proto.on_answer(5 * T_NS, 0.2, 0.1)          # late: p held, wait not released
    proto.tick(0.49)
    assert io.stamps == [0] and proto.lockstep_misses == 0
    proto.tick(0.5)
    assert io.stamps == [0, T_NS] and proto.lockstep_misses == 1
    assert io.published[1][1]["lockstep_misses"] == 1.0 and io.published[1][1]["p"] == 0.2
    # the deadline restarts with each sample
    proto.tick(0.99)
    assert len(io.stamps) == 2
    proto.tick(1.0)
    assert len(io.stamps) == 3 and proto.lockstep_misses == 2


def test_pause_while_waiting_holds_the_step():
    proto, io, _ = make()
    proto.start(0.0)
    proto.set_paused(True, 0.001)
    proto.on_answer(0, 0.1, 0.002)
    assert io.stamps == [0] and proto.held is Held.STEP and proto.awaiting_ns is None
    proto.set_paused(False, 5.0)
    assert io.stamps == [0, T_NS] and proto.awaiting_ns == T_NS


def test_timeout_while_paused_counts_and_holds():
    proto, io, _ = make(timeout=0.1)
    proto.start(0.0)
    proto.set_paused(True, 0.01)
    proto.tick(0.2)
    assert proto.lockstep_misses == 1 and proto.held is Held.STEP and io.stamps == [0]
    proto.tick(0.5)
    assert proto.lockstep_misses == 1
    proto.set_paused(False, 1.0)
    assert io.stamps == [0, T_NS]


def test_set_paused_twice_is_one_change():
    proto, io, _ = make()
    proto.start(0.0)
    proto.set_paused(True, 0.0)
    proto.set_paused(True, 0.0)
    assert sum("paused at" in t for _, t in io.logs) == 1
    proto.set_paused(False, 0.0)
    proto.set_paused(False, 0.0)
    assert sum("resumed at" in t for _, t in io.logs) == 1


def answer_all(proto, io, p=0.1, upto=None):
    """Answer every sample the protocol publishes (lockstep), until it stops publishing."""
    k = 0
    while k < len(io.published) and (upto is None or k < upto):
        proto.on_answer(io.published[k][0], p, 0.0)
        k += 1


@pytest.mark.parametrize("at, held_ns", [(0.05, 5 * T_NS), (0.045, 5 * T_NS)])
def test_pause_at_pauses_before_the_first_sample_at_or_after_it(at, held_ns):
    proto, io, _ = make(pause_at=at)
    proto.start(0.0)
    answer_all(proto, io)
    assert io.stamps == [k * T_NS for k in range(5)]
    assert proto.paused and proto.pause_at == 0.0 and io.pauses == 1
    assert proto.held is Held.PUBLISH and proto.awaiting_ns is None
    assert f"pause_at = {at:g} s reached: paused at t = 0.05 s" in io.text()
    proto.tick(100.0)
    assert len(io.stamps) == 5
    proto.set_paused(False, 100.0)
    assert io.stamps[-1] == held_ns and proto.awaiting_ns == held_ns


def test_pause_at_set_at_run_time_and_cleared():
    proto, io, _ = make()
    proto.start(0.0)
    proto.set_pause_at(0.02)
    answer_all(proto, io)
    assert io.stamps == [0, T_NS] and proto.paused
    proto.set_pause_at(0.04)
    proto.set_pause_at(0.0)            # cleared before it is reached: never pauses
    proto.set_paused(False, 0.0)
    answer_all(proto, io, upto=10)
    assert len(io.stamps) == 11 and not proto.paused


def test_duration_finishes_after_the_last_sample_and_ignores_what_follows():
    proto, io, _ = make(dict(duration=0.05, p_init=0.1), timeout=0.1)
    proto.start(0.0)
    answer_all(proto, io)
    assert io.stamps == [k * T_NS for k in range(5)]
    assert proto.done and io.summary.startswith("finished at t = 0.05 s: 5 samples")
    assert "lockstep misses = 0, refused p = 0" in io.summary
    proto.on_answer(4 * T_NS, 0.9, 1.0)
    proto.tick(10.0)
    proto.set_paused(True, 11.0)
    proto.set_paused(False, 12.0)
    assert len(io.stamps) == 5


def test_summary_counts_misses_of_the_last_sample():
    proto, io, _ = make(dict(duration=0.03), timeout=0.1)
    proto.start(0.0)
    for i in range(1, 4):
        proto.tick(0.1 * i)
    assert proto.done and "3 samples" in io.summary and "lockstep misses = 3" in io.summary


# -- bad p -------------------------------------------------------------------------------
def test_bad_p_clamped_ignored_and_warned_at_most_every_interval():
    proto, io, sim = make()
    proto.start(0.0)
    proto.on_answer(7, 1.5, 0.0)
    proto.on_answer(7, math.nan, 1.0)
    proto.on_answer(7, -2.0, 2.0)
    warnings = [t for lvl, t in io.logs if lvl == "warning"]
    assert warnings == ["mark_probability 1.5 clamped to [0, 1]; 1 refused value(s) since the "
                        "last warning, 1 clamped and 0 ignored in all"]
    proto.on_answer(7, math.inf, WARN_INTERVAL)
    warnings = [t for lvl, t in io.logs if lvl == "warning"]
    assert warnings[-1] == ("mark_probability inf ignored (not finite); 3 refused value(s) since "
                            "the last warning, 2 clamped and 2 ignored in all")
    assert sim.sample()["p"] == 0.0 and proto.late_answers == 4


# -- real time -------------------------------------------------------------------------
def test_real_time_samples_due_on_the_wall_clock():
    proto, io, _ = make(rtf=2.0)          # a sample every 5 ms of wall time
    proto.start(10.0)
    assert io.stamps == [0] and proto.awaiting_ns is None
    proto.tick(10.004)
    assert io.stamps == [0]
    proto.tick(10.0151)
    assert io.stamps == [0, T_NS, 2 * T_NS, 3 * T_NS]
    proto.on_answer(123, 0.3, 10.016)       # any stamp: applied, nothing counted
    proto.tick(10.0201)
    assert io.published[-1][1]["p"] == 0.3 and proto.late_answers == 0


def test_real_time_catch_up_is_limited_per_tick():
    proto, io, _ = make(rtf=10.0)     # a sample every ms of wall time
    proto.start(0.0)
    proto.tick(0.45001)               # 450 samples due: behind, but less than RESYNC
    assert len(io.stamps) == 1 + CATCH_UP
    proto.tick(0.45002)
    assert len(io.stamps) == 1 + 2 * CATCH_UP
    for _ in range(5):
        proto.tick(0.45003)
    assert io.stamps[-1] == 450 * T_NS and proto.stalls == 0


def test_real_time_stall_resynchronises_instead_of_catching_up():
    """Issue 18, defect 4: after SIGSTOP 5 s the plant caught up at 1.2-1.8x wall speed."""
    proto, io, _ = make(rtf=1.0)
    proto.start(0.0)
    proto.tick(0.0101)
    assert io.stamps == [0, T_NS]
    proto.tick(5.0101)                 # stalled for 5 s: the next sample now, no catch-up
    assert io.stamps == [0, T_NS, 2 * T_NS]
    # sample 2 was due at 0.02 s: 4.9901 s of wall time behind, not caught up
    assert proto.stalls == 1 and abs(proto.skipped_time - 4.9901) < 1e-9
    sample = io.published[-1][1]
    assert sample["stalls"] == 1.0 and sample["skipped_time"] == proto.skipped_time
    warnings = [t for lvl, t in io.logs if lvl == "warning"]
    assert len(warnings) == 1 and "stalled: 4.990 s" in warnings[0] and "resynchronised" in warnings[0]
    proto.tick(5.0151)
    assert io.stamps[-1] == 2 * T_NS    # and on the wall clock from there
    proto.tick(5.0202)
    assert io.stamps[-1] == 3 * T_NS
    proto.tick(5.0202 + RESYNC * 0.9)  # behind less than RESYNC: caught up as before
    assert io.stamps[-1] == 3 * T_NS + int(RESYNC * 0.9 * 100) * T_NS and proto.stalls == 1
    proto.tick(20.0)                   # a second stall is counted again, logged again
    assert proto.stalls == 2 and len([1 for lvl, _ in io.logs if lvl == "warning"]) == 2


def test_real_time_pause_has_no_catch_up():
    proto, io, _ = make(rtf=1.0)
    proto.start(0.0)
    proto.tick(0.0301)
    assert io.stamps[-1] == 3 * T_NS
    proto.set_paused(True, 0.035)
    proto.tick(50.0)
    assert io.stamps[-1] == 3 * T_NS
    proto.set_paused(False, 100.0)
    proto.tick(100.005)
    assert io.stamps[-1] == 3 * T_NS
    proto.tick(100.0101)
    assert io.stamps[-1] == 4 * T_NS


def test_real_time_pause_at_holds_the_sample_until_resumed():
    proto, io, _ = make(rtf=1.0, pause_at=0.05)
    proto.start(0.0)
    proto.tick(0.2)
    assert io.stamps[-1] == 4 * T_NS and proto.paused and proto.held is Held.PUBLISH
    proto.tick(10.0)
    assert io.stamps[-1] == 4 * T_NS
    proto.set_paused(False, 20.0)
    assert io.stamps[-1] == 5 * T_NS          # published on resume, due now
    proto.tick(20.0101)
    assert io.stamps[-1] == 6 * T_NS


def test_real_time_paused_at_start_up_starts_the_clock_on_resume():
    proto, io, _ = make(rtf=1.0, paused=True)
    proto.start(0.0)
    proto.tick(30.0)
    assert io.published == []
    proto.set_paused(False, 40.0)
    assert io.stamps == [0]
    proto.tick(40.0101)
    assert io.stamps == [0, T_NS]


def test_real_time_duration():
    proto, io, _ = make(dict(duration=0.1), rtf=1.0)
    proto.start(0.0)
    proto.tick(0.45)        # every sample due (less than RESYNC behind)
    assert len(io.stamps) == 10 and proto.done
    assert io.summary.startswith("finished at t = 0.1 s: 10 samples")


@pytest.mark.parametrize("rtf, timeout, expected", [
    (1.0, 1.0, 0.01), (2.0, 1.0, 0.005), (1000.0, 1.0, MIN_TICK), (0.1, 1.0, POLL),
    (0.0, 1.0, POLL), (0.0, 0.02, 0.005), (0.0, 1e-5, MIN_TICK)])
def test_tick_period(rtf, timeout, expected):
    proto, _, _ = make(rtf=rtf, timeout=timeout)
    assert proto.tick_period == pytest.approx(expected)


# -- determinism -------------------------------------------------------------------------
def law(q):
    return min(1.0, max(0.0, 0.1 + 0.002 * (q - 100.0)))


def test_lockstep_equals_the_in_process_loop_bit_for_bit():
    # a protocol run with pauses, a late answer, a pause_at and a miss (the answer
    # to sample 30 never comes: its successor runs with the previous p)
    values = dict(scenario="paper_robustness", seed=5, duration=1.0, q_init=30.0)
    proto, io, _ = make(values, timeout=0.5, pause_at=0.42)
    proto.start(0.0)
    now = 0.0
    k = 0
    while not proto.done:
        now += 0.001
        if k < len(io.published):
            t_ns, s = io.published[k]
            if k == 12:
                proto.on_answer(t_ns + 1, 0.9, now)      # late: it changes p
            if k == 20:
                proto.set_paused(True, now)
            if k == 30:
                proto.tick(now + 1.0)                     # no answer: a miss
                now += 1.0
            else:
                proto.on_answer(t_ns, law(s["q"]), now)
            if k == 20:
                proto.set_paused(False, now)
            k += 1
        if proto.paused:
            proto.set_paused(False, now)
    assert proto.lockstep_misses == 1 and proto.late_answers == 1
    # the same answers in-process
    sim = PlantSimulator(values)
    for k, (t_ns, s) in enumerate(io.published):
        ref = sim.sample()
        assert t_ns == sim.t_ns
        assert {key: s[key] for key in ref} == ref, k
        if k == 12:
            sim.set_mark_probability(0.9)
        if k != 30:
            sim.set_mark_probability(law(ref["q"]))
        sim.advance()
    assert len(io.published) == 100


def test_real_time_a_model_on_the_wall_clock_reads_what_it_missed():
    """model = linux: its data plane took the samples a stalled node missed; skipping past
    them would leave the node reading the network late by the stall from then on."""
    proto, io, sim = make(rtf=1.0)
    sim.model.wall_clock = True
    proto.start(0.0)
    proto.tick(0.0101)
    proto.tick(5.0101)                 # 5 s stall: the missed samples are read, CATCH_UP a tick
    assert io.stamps[-1] == (1 + CATCH_UP) * T_NS and proto.stalls == 0
    for i in range(1, 5):
        proto.tick(5.0101 + 0.001 * i)
    assert io.stamps[-1] == 501 * T_NS and proto.skipped_time == 0.0


def test_lockstep_a_stall_of_the_plant_is_no_miss():
    """Found with issue 18's fault sequence: SIGSTOP of a lockstep plant for 2 s; on SIGCONT its
    timer ran before the answer waiting in the queue and counted a miss (then held the old p)."""
    proto, io, sim = make(timeout=0.25)
    proto.start(0.0)
    proto.tick(0.01)
    assert proto.awaiting_ns == 0
    proto.tick(2.01)                    # stalled for 2 s: no miss, the wait goes on
    assert proto.lockstep_misses == 0 and proto.awaiting_ns == 0
    proto.on_answer(0, 0.3, 2.011)      # the answer that waited in the queue
    assert io.stamps == [0, T_NS] and sim.sample()["p"] == 0.3
    proto.tick(2.3)                     # and a real timeout still counts
    assert proto.lockstep_misses == 1
