"""The tuner's push bookkeeping, every transition, without ROS (aqm_tuner.push)."""

import json
import math
import threading

import pytest

from aqm_common.jsonutil import dumps
from aqm_tuner.push import (DESIGNED, DESIGNING, FAILED, PushBookkeeping, busy_message,
                            design_from_result, result_values)

VALUES = {"N": 50.0, "C": 300.0}
T1 = {"kp": 1.0, "ki": 2.0, "kd": 3.0}
T2 = {"kp": 1.5, "ki": 2.5, "kd": 3.5}
D1 = {"gains": {"Kp": 1.0}, "stable": True, "psi_limit": None, "r1_range": [-2.0, 6.7]}
D2 = {"gains": {"Kp": 1.5}, "stable": True, "psi_limit": None, "r1_range": [-2.0, 6.0]}


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def designed(book, why, values=VALUES, design=D1, target=T1, force_push=False):
    """A request the worker takes and designs (``design``, ``target``); returns its job."""
    job = book.request(values, why, force_push=force_push)
    book.take_job(0)
    book.designed(job, design, target)
    return job


def designed_and_pushed(book, values=VALUES, design=D1, target=T1):
    job = book.request(values, "test")
    assert book.take_job(0) is job
    assert book.designed(job, design, target)
    push = book.start_push(True)
    assert push is not None and push.target == target
    assert not book.push_done(push, True)
    return job


def push_confirmed(book, generation, target):
    """Start the wanted push (it must be for ``generation`` and ``target``); the controller confirms."""
    push = book.start_push(True)
    assert (push.generation, push.target) == (generation, target)
    assert not book.push_done(push, True)


def test_request_design_push_confirm():
    book = PushBookkeeping()
    job = book.request(VALUES, "start-up")
    s = book.status()
    assert (s.generation, s.state, s.design, s.pushed, s.why) == (1, DESIGNING, None, False, "start-up")
    assert book.start_push(True) is None            # nothing to push before a design
    assert book.take_job(0) is job and book.running is job and job.values == VALUES
    assert book.take_job(0) is None                  # one job, taken once
    assert book.designed(job, D1, T1) and book.running is None
    s = book.status()
    assert (s.state, s.design, s.pushed) == (DESIGNED, D1, False) and book.target == T1
    assert book.start_push(False) is None            # the controller is not there yet
    push = book.start_push(True)
    assert (push.generation, push.target) == (1, T1)
    assert book.start_push(True) is None             # one push in flight, and none wanted
    assert book.push_done(push, True) is False       # nothing more to push
    s = book.status()
    assert s.pushed and s.push_error == "" and book.start_push(True) is None


def test_refused_push_is_reported_and_not_confirmed():
    book = PushBookkeeping()
    job = designed(book, "t")
    push = book.start_push(True)
    assert book.push_done(push, False, "kp = -1.0 is out of range") is False
    s = book.status()
    assert not s.pushed and s.push_error == "kp = -1.0 is out of range"
    out = book.wait_settled(job.generation, 5.0)
    assert not out.success and "push failed: kp = -1.0" in out.reason and out.design == D1


def test_auto_push_off_designs_without_pushing_and_the_retune_service_forces_it():
    book = PushBookkeeping(auto_push=False)
    designed(book, "parameter change")
    assert book.start_push(True) is None
    assert book.read_token() is None                 # no drift check without auto_push
    forced = designed(book, "retune service", force_push=True)
    push = book.start_push(True)
    assert push is not None and push.generation == forced.generation
    book.push_done(push, True)
    assert book.wait_settled(forced.generation, 5.0).success
    # the force ends with the request it was for
    designed(book, "parameter change", design=D2, target=T2)
    assert book.start_push(True) is None


def test_a_newer_request_supersedes_a_running_design_and_waiting_ones_coalesce():
    book = PushBookkeeping()
    a = book.request(VALUES, "a")
    assert book.take_job(0) is a                     # a's design runs
    b = book.request({"N": 40.0}, "b")
    c = book.request({"N": 45.0}, "c")
    assert not book.is_current(a) and book.is_current(c)
    assert book.status().state == DESIGNING and book.status().generation == 3
    assert book.designed(a, D1, T1) is False         # a's result is discarded
    assert book.target is None and book.start_push(True) is None
    assert book.take_job(0) is c                     # b is never designed
    assert book.take_job(0) is None
    assert book.design_failed(b, "x") is False       # a stale failure changes nothing
    assert book.designed(c, D2, T2)
    assert book.status().generation == 3 and book.status().state == DESIGNED
    assert book.start_push(True).target == T2
    assert b.generation == 2


def test_while_a_newer_generation_designs_the_result_says_so_and_the_target_stays():
    book = PushBookkeeping()
    designed_and_pushed(book)
    job = book.request({"N": 40.0}, "parameter change N=40.0")
    s = book.status()
    assert (s.generation, s.state, s.design, s.pushed) == (2, DESIGNING, None, False)
    assert book.target == T1                         # the controller is kept at its gains
    # a drift meanwhile re-pushes the design the controller should hold
    token = book.read_token()
    assert book.observed(token, {**T1, "kp": 9.0}) == {"kp": 9.0}
    push = book.start_push(True)
    assert (push.generation, push.target) == (1, T1)
    book.push_done(push, True)
    assert not book.status().pushed                  # generation 2 is not pushed yet
    book.take_job(0)
    book.designed(job, D2, T2)
    push_confirmed(book, 2, T2)
    assert book.status().pushed


def test_a_design_that_arrives_during_a_push_is_pushed_when_the_push_returns():
    book = PushBookkeeping()
    designed(book, "a")
    first = book.start_push(True)
    designed(book, "b", {"N": 40.0}, D2, T2)
    assert book.start_push(True) is None             # still in flight
    assert book.push_done(first, True) is True       # another push is wanted now
    assert not book.status().pushed                  # generation 1 confirmed, 2 not yet
    push_confirmed(book, 2, T2)
    assert book.status().pushed


def test_a_failed_design_is_published_and_the_controller_keeps_its_gains():
    book = PushBookkeeping()
    designed_and_pushed(book)
    job = book.request({"N": 40.0}, "parameter change")
    book.take_job(0)
    assert book.design_failed(job, "AttributeError: boom")
    s = book.status()
    assert (s.generation, s.state, s.design, s.design_error, s.pushed) == (
        2, FAILED, None, "AttributeError: boom", False)
    assert book.target == T1 and book.start_push(True) is None
    out = book.wait_settled(job.generation, 5.0)
    assert not out.success and out.reason == "design failed: AttributeError: boom"
    # drift still re-pushes the gains the controller should keep
    assert book.observed(book.read_token(), {**T1, "kd": 0.0}) == {"kd": 0.0}
    assert book.start_push(True).target == T1


def test_drift_and_restart_repush_only_with_auto_push():
    book = PushBookkeeping()
    assert book.read_token() is None                 # nothing designed yet
    designed_and_pushed(book)
    token = book.read_token()
    assert token[1] == list(T1)
    assert book.observed(token, dict(T1)) == {}      # in step: nothing to do
    assert book.start_push(True) is None
    # a restarted controller comes back with its start-up values
    assert book.observed(book.read_token(), {"kp": 0.0, "ki": 2.0, "kd": 0.0}) == {"kp": 0.0, "kd": 0.0}
    push = book.start_push(True)
    assert push.target == T1
    assert book.read_token() is None                 # no drift check while a push is in flight
    book.push_done(push, True)
    # a read that overlapped a push is out of date: ignored
    stale = book.read_token()
    book.observed(book.read_token(), {"kp": 0.0})
    book.push_done(book.start_push(True), True)
    assert book.observed(stale, {"kp": 0.0}) == {}
    assert book.start_push(True) is None
    # hand tuning is kept with auto_push off
    book.auto_push = False
    assert book.read_token() is None
    assert book.observed(stale[:1] + (list(T1),), {"kp": 0.0}) == {}


def test_a_push_without_answer_expires_and_its_late_answer_is_ignored():
    clock = Clock()
    book = PushBookkeeping(clock=clock)
    designed(book, "a")
    push = book.start_push(True)
    clock.t += 4.0
    assert book.expire_push(5.0) is None             # not yet
    clock.t += 2.0
    assert book.expire_push(5.0) is push
    assert book.status().push_error == "no answer within 5 s" and not book.status().pushed
    assert book.push_done(push, True) is False       # too late: ignored
    assert not book.status().pushed
    again = book.start_push(True)                    # and it is pushed again
    assert again is not None and again is not push
    book.push_done(again, True)
    assert book.status().pushed and book.status().push_error == ""


def test_wait_settled_blocks_until_the_push_and_a_newer_generation_settles_an_older_request():
    book = PushBookkeeping()
    a = book.request(VALUES, "retune service", force_push=True)
    outcome = []
    waiter = threading.Thread(target=lambda: outcome.append(book.wait_settled(a.generation, 30.0)))
    waiter.start()
    book.take_job(0)
    b = book.request({"N": 40.0}, "parameter change")   # supersedes a
    book.designed(a, D1, T1)
    waiter.join(0.05)
    assert waiter.is_alive()                          # still designing: it waits
    book.take_job(0)
    book.designed(b, D2, T2)
    waiter.join(0.05)
    assert waiter.is_alive()                          # designed, not yet pushed
    book.push_done(book.start_push(True), True)
    waiter.join(5)
    assert not waiter.is_alive()
    out = outcome[0]
    assert out.success and out.generation == b.generation and out.design == D2


def test_wait_settled_gives_up_after_the_push_timeout_without_a_controller():
    clock = Clock()
    book = PushBookkeeping(clock=clock)
    job = designed(book, "retune service", force_push=True)
    clock.t += 5.0
    out = book.wait_settled(job.generation, 5.0)
    assert not out.success and out.reason == "not pushed within 5 s: controller not available"
    assert out.design == D1


def test_a_forced_request_superseded_by_a_plain_one_is_still_pushed():
    book = PushBookkeeping(auto_push=False)
    a = book.request(VALUES, "retune service", force_push=True)
    book.take_job(0)
    b = book.request({"N": 40.0}, "parameter change")
    book.designed(a, D1, T1)
    book.take_job(0)
    book.designed(b, D2, T2)
    push = book.start_push(True)
    assert push is not None and push.generation == b.generation
    book.push_done(push, True)
    assert book.wait_settled(a.generation, 1.0).success


def test_close_releases_the_worker_and_the_waiters_and_discards_results():
    book = PushBookkeeping()
    job = book.request(VALUES, "a")
    assert book.take_job(0) is job
    results = []
    worker = threading.Thread(target=lambda: results.append(book.take_job()))
    waiter = threading.Thread(target=lambda: results.append(book.wait_settled(job.generation, 30.0)))
    worker.start()
    waiter.start()
    book.close()
    worker.join(5)
    waiter.join(5)
    assert not worker.is_alive() and not waiter.is_alive()
    assert None in results
    out = next(r for r in results if r is not None)
    assert not out.success and "shutting down" in out.reason
    assert book.designed(job, D1, T1) is False and book.target is None
    assert book.start_push(True) is None


def test_settled_generations_are_forgotten_after_a_while():
    book = PushBookkeeping()
    for _ in range(200):
        designed_and_pushed(book)
    assert len(book._settled) <= 70


@pytest.mark.parametrize("design", [
    {"gains": {"Kp": 0.0021, "Ki": 0.0015}, "stable": True, "psi_limit": None, "unstable_roots": 0,
     "r1_range": [-1.99, 6.73], "rightmost_roots": [[-0.84, 0.35]], "coefficients": "derived",
     "margins": {"gain_margin": "inf", "phase_margin": 67.1}},
])
def test_result_message_carries_the_design_as_one_json_value(design):
    book = PushBookkeeping()
    job = book.request(VALUES, "start-up")
    v = result_values(book.status())
    assert v["generation"] == 1.0 and v["state"] == DESIGNING and v["pushed"] == 0.0
    assert v["design"] == "null" and design_from_result(v) is None
    book.take_job(0)
    book.designed(job, design, T1)
    v = result_values(book.status())
    assert isinstance(v["design"], str)
    back = design_from_result(v)
    # the same document, types included: true stays true, null null, lists lists, ints ints
    assert dumps(back, sort_keys=True) == json.dumps(design, sort_keys=True)
    assert back["stable"] is True and back["psi_limit"] is None and back["unstable_roots"] == 0
    assert isinstance(back["unstable_roots"], int) and back["r1_range"] == [-1.99, 6.73]
    assert back["margins"]["gain_margin"] == math.inf
    # what a DiagnosticArray gives back (every value a string) decodes the same
    as_text = {k: (x if isinstance(x, str) else repr(x)) for k, x in v.items()}
    assert design_from_result(as_text) == back
    book.push_done(book.start_push(True), True)
    v = result_values(book.status())
    assert v["pushed"] == 1.0 and v["push_error"] == "" and v["design_error"] == ""


def test_the_retune_service_is_busy_while_a_call_is_in_progress():
    """Issue 18, defect 5: 50 concurrent ~/retune calls queued with no answer; now one call at a
    time, the others answered at once with busy (nothing designed for them)."""
    book = PushBookkeeping()
    job, g = book.begin_retune(VALUES)
    assert job is not None and g == job.generation == 1
    for _ in range(49):
        assert book.begin_retune(VALUES) == (None, 1)
    assert book.status().generation == 1            # no request accepted for the busy calls
    assert busy_message(1) == "busy: design 1 in progress"
    # a parameter change is never busy: it supersedes as before
    newer = book.request(VALUES, "parameter change N=40.0")
    assert newer.generation == 2 and book.begin_retune(VALUES) == (None, 1)
    book.end_retune(2)                              # not the call in progress: nothing changes
    assert book.begin_retune(VALUES) == (None, 1)
    book.end_retune(1)
    job, g = book.begin_retune(VALUES)
    assert g == job.generation == 3
    assert job is book.take_job(0)


def test_a_starting_tuner_pushes_nothing_before_it_read_the_controllers_network():
    """Issue 18, defect 3: a restarted tuner re-designed for its params file and pushed over
    the network set at run time."""
    from aqm_tuner.push import adopted_network, design_network

    own = {"N": 50.0, "C": 300.0, "Tp": 0.2, "q0": 100.0}
    assert design_network(own) == [50.0, 300.0, 0.2, 100.0]
    # the controller holds no design network (fresh, hand-set, an older controller) or ours
    for value in ([0.0, 0.0, 0.0, 0.0], None, [], [1.0, 2.0], "x", [50.0, 300.0, 0.2, 100.0],
                  [math.nan, 300.0, 0.2, 100.0]):
        assert adopted_network(value, own) is None, value
    assert adopted_network([40.0, 250.0, 0.3, 100.0], own) == {"N": 40.0, "C": 250.0, "Tp": 0.3,
                                                              "q0": 100.0}
    book = PushBookkeeping(startup_check=True)
    job = designed(book, "start-up")
    assert book.startup_check_pending and book.start_push(True) is None
    assert book.read_token() is None                  # no drift re-push either
    # adopting: the start-up design is never pushed, the adopted network's design is
    book.startup_checked(adopt=True)
    assert not book.startup_check_pending and book.start_push(True) is None
    adopted = book.request({"N": 40.0}, "adopted from the controller N=40.0")
    assert book.take_job(0) is adopted and book.designed(adopted, D2, T2)
    push = book.start_push(True)
    assert push.generation == adopted.generation == job.generation + 1 and push.target == T2
    # not adopting: the start-up design is pushed once the check is done
    book = PushBookkeeping(startup_check=True)
    designed(book, "start-up")
    book.startup_checked(adopt=False)
    assert book.start_push(True).target == T1
    # an adoption the tuner refuses falls back to its own design
    book = PushBookkeeping(startup_check=True)
    designed(book, "start-up")
    book.startup_checked(adopt=True)
    book.cancel_adoption()
    assert book.start_push(True).target == T1
