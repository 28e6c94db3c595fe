"""The controller's lock on the plant's stream (issue 18, defects 1 and 2), without ROS."""

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from aqm_pid_controller import make_law
from aqm_pid_controller.streams import ACCEPT, CONFIRM, FOREIGN, HOLD, SILENCE, StreamLock
from aqm_pid_controller.supervisor import LawSupervisor

PLANT, PROBE = b"plant-gid", b"probe-gid"
T = 0.01
#: the probe's stray stamps: 10 s in the past, 10 s in the future, 2^31 - 1 s
STRAYS = (-10.0, 10.0, None)
PID = {"kp": 2e-3, "ki": 1e-3, "kd": 1e-3}


def stray_stamp(kind, t):
    return float(2**31 - 1) if kind is None else t + kind


def plant_samples(n, t0=20.0):
    return [(t0 + k * T, 100.0 + 40.0 * math.sin(0.03 * k)) for k in range(n)]


def test_another_publishers_samples_are_foreign_and_change_nothing():
    lock = StreamLock(stale_timeout=1.0)
    assert lock.judge(PLANT, 20.0, True, now=0.0, sequence=1) == ACCEPT
    for k, kind in enumerate(STRAYS):
        assert lock.judge(PROBE, stray_stamp(kind, 20.0), True, now=0.001, sequence=1 + k) == FOREIGN
    assert lock.judge(PROBE, math.nan, False, now=0.001) == FOREIGN      # invalid too
    assert lock.t_last == 20.0 and lock.foreign_samples == 3
    assert lock.judge(PLANT, 20.01, True, now=0.002, sequence=2) == ACCEPT
    assert lock.lost_samples == 0 and lock.held_samples == 0 and lock.locks == 1


def test_lost_samples_count_per_stream_not_across_publishers():
    """Defect 2: the sequence numbers of two publishers were diffed (~14,000 'lost' per stray)."""
    lock = StreamLock(stale_timeout=1.0)
    for k in range(5):
        lock.judge(PLANT, 1.0 + k * T, True, now=0.0, sequence=14_000 + k)
        lock.judge(PROBE, 1.0 - 10.0, True, now=0.0, sequence=1 + k)
    assert lock.lost_samples == 0
    lock.judge(PLANT, 1.05 + T, True, now=0.0, sequence=14_006)   # 14,005 never arrived
    assert lock.lost_samples == 1


def test_one_discontinuity_of_the_locked_stream_is_held_and_dropped():
    for outlier in (5.0, 30.0, 2.0**31 - 1, 20.05):   # back, ahead, far ahead, repeated
        lock = StreamLock(stale_timeout=1.0)
        for k in range(6):
            assert lock.judge(PLANT, 20.0 + k * T, True, now=0.0) == ACCEPT
        assert lock.judge(PLANT, outlier, True, now=0.0) == HOLD
        assert lock.t_last == 20.05
        assert lock.judge(PLANT, 20.06, True, now=0.0) == ACCEPT      # the timeline goes on
        assert lock.held_samples == 1


def test_a_persistent_discontinuity_goes_to_the_law_after_confirm_samples():
    lock = StreamLock(stale_timeout=1.0)
    lock.judge(PLANT, 20.0, True, now=0.0)
    verdicts = [lock.judge(PLANT, k * T, True, now=0.0) for k in range(CONFIRM + 1)]
    assert verdicts == [HOLD] * (CONFIRM - 1) + [ACCEPT, ACCEPT]
    assert lock.t_last == CONFIRM * T
    # held samples that are not continuous among themselves never confirm
    lock = StreamLock(stale_timeout=1.0)
    lock.judge(PLANT, 20.0, True, now=0.0)
    assert all(lock.judge(PLANT, t, True, now=0.0) == HOLD for t in (5.0, 1.0, 9.0, 3.0, 50.0, 40.0))


def test_a_silent_publisher_is_replaced_and_the_new_stream_needs_persistence():
    lock = StreamLock(stale_timeout=1.0)
    for k in range(3):
        lock.judge(PLANT, 20.0 + k * T, True, now=k * 1e-3, sequence=500 + k)
    restarted = b"plant-2"
    # not silent long enough: foreign
    assert lock.judge(restarted, 0.0, True, now=0.002 + SILENCE / 2, sequence=1) == FOREIGN
    t0 = 0.002 + 1.01 * SILENCE
    got = [lock.judge(restarted, k * T, True, now=t0 + k * 1e-3, sequence=2 + k) for k in range(CONFIRM)]
    assert got == [HOLD] * (CONFIRM - 1) + [ACCEPT]
    assert lock.locked == restarted and lock.locks == 2 and lock.lost_samples == 0
    assert lock.judge(PLANT, 20.03, True, now=t0 + 0.01) == FOREIGN     # the old one is foreign now


def test_a_stray_in_a_silence_cannot_keep_the_plant_out():
    lock = StreamLock(stale_timeout=1.0)
    lock.judge(PLANT, 20.0, True, now=0.0)
    # the plant pauses (aqm run's retune pause); a stray arrives after the silence
    assert lock.judge(PROBE, 10.0, True, now=2 * SILENCE) == HOLD
    assert lock.locked == PROBE
    # the plant's next sample continues the timeline: it takes the lock back at once
    assert lock.judge(PLANT, 20.01, True, now=2 * SILENCE + 0.01) == ACCEPT
    assert lock.locked == PLANT and lock.t_last == 20.01
    assert lock.judge(PROBE, 10.01, True, now=2 * SILENCE + 0.02) == FOREIGN


def test_without_publisher_ids_one_stream_still_needs_persistence():
    lock = StreamLock(stale_timeout=1.0)
    lock.judge(None, 20.0, True, now=0.0)
    for kind in STRAYS:
        assert lock.judge(None, stray_stamp(kind, 20.0), True, now=0.0) == HOLD
        assert lock.judge(None, lock.t_last + T, True, now=0.0) == ACCEPT


def test_invalid_samples_never_lock_and_are_the_laws_to_count():
    lock = StreamLock(stale_timeout=1.0)
    assert lock.judge(PROBE, math.inf, False, now=0.0) == ACCEPT     # no lock yet: the law counts it
    assert lock.locks == 0
    assert lock.judge(PLANT, 1.0, True, now=0.0) == ACCEPT and lock.locked == PLANT
    assert lock.judge(PLANT, 1.01, False, now=0.0, sequence=None) == ACCEPT
    assert lock.t_last == 1.0


def drive(sup, items):
    """Feed (publisher, t, q) items; return the answers to the plant's samples."""
    out = []
    for k, (pub, t, q) in enumerate(items):
        p = sup.answer(t, q, None, pub, now=k * 1e-4)
        if pub == PLANT:
            out.append(p)
        else:
            assert p is None
    return out


def test_a_stray_does_not_wipe_the_integrator():
    """Defect 1: a stamp 10 s in the past reset the PID (integral -0.092 -> 0); a stamp in the
    future made the next genuine sample 'backward' (reset)."""
    samples = plant_samples(400)
    law = make_law(PID)
    ref = [law.update(t, q) for t, q in samples]
    for kind in STRAYS:
        sup = LawSupervisor(make_law(PID))
        items = [(PLANT, t, q) for t, q in samples[:200]]
        items.append((PROBE, stray_stamp(kind, samples[199][0]), 100.0))
        items += [(PLANT, t, q) for t, q in samples[200:]]
        assert drive(sup, items) == ref
        assert sup.law.resets == 0 and sup.law.gaps == 0
        assert sup.law.state()["integral"] == law.state()["integral"] != 0.0
        assert sup.state()["foreign_samples"] == 1.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 399),
                          st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                                    st.sampled_from([0.0, -10.0, 10.0, 2.0**31 - 1])),
                          st.floats(allow_nan=True, allow_infinity=True)), max_size=30))
def test_any_foreign_messages_leave_the_answers_to_the_plant_unchanged(strays):
    samples = plant_samples(400)
    law = make_law(PID)
    ref = [law.update(t, q) for t, q in samples]
    at = {}
    for k, t, q in strays:
        at.setdefault(k, []).append((PROBE, t, q))
    items = []
    for k, (t, q) in enumerate(samples):
        items += at.get(k, [])
        items.append((PLANT, t, q))
    sup = LawSupervisor(make_law(PID))
    assert drive(sup, items) == ref
