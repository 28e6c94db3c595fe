"""Property-based tests (hypothesis, issue 9): whatever the samples, stamps and parameters.

- any sequence of finite, infinite, NaN, negative and huge queue samples with any stamps
  (backward, repeated, far future, non-finite) gives a finite p in [p_min, p_max] on every
  law, with every parameter set the table admits, and every internal value stays finite;
- the supervisor (fail-safe, take-over, statistics) keeps that promise too;
- any parameter set either applies entirely or changes nothing.
"""

import math

from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from aqm_common.params import ParameterError
from aqm_pid_controller import make_law
from aqm_pid_controller.params import SPECS, check
from aqm_pid_controller.registry import LAW_CLASSES
from aqm_pid_controller.supervisor import LawSupervisor

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
SPEC = {s.name: s for s in SPECS}
#: parameters that do not change a law's arithmetic (strings of the node, read-only law)
_SKIP = {"law", "plant_telemetry_topic"}

# -- samples ------------------------------------------------------------------------
WEIRD_Q = [math.nan, math.inf, -math.inf, -1.0, -1e-300, -0.0, 0.0, 5e-324, 1e300, 1.7e308,
           1e9, 1e12, 2e12]
queue = st.one_of(st.floats(0.0, 2000.0), st.sampled_from(WEIRD_Q),
                  st.floats(allow_nan=True, allow_infinity=True))
#: the next stamp: a step from the last finite one, or an absolute value
WEIRD_STEP = [0.0, -0.5, -1e9, 5e-324, 1e-300, 1e-9, 3599.0, 3600.0, 3601.0, 1e300, math.nan,
              math.inf, -math.inf]
stamp = st.one_of(
    st.tuples(st.just("step"), st.floats(1e-4, 0.1)),
    st.tuples(st.just("step"), st.sampled_from(WEIRD_STEP)),
    st.tuples(st.just("step"), st.floats(-10.0, 10.0)),
    st.tuples(st.just("at"), st.floats(allow_nan=True, allow_infinity=True)),
)
samples = st.lists(st.tuples(stamp, queue), min_size=1, max_size=60)


def stamps_and_queues(events, t0=1.0):
    t_last = t0
    for (how, x), q in events:
        t = t_last + x if how == "step" else x
        if math.isfinite(t):
            t_last = t
        yield t, q


# -- parameters ---------------------------------------------------------------------
def value_of(spec):
    """Any value the spec admits (its edges included)."""
    if spec.choices is not None:
        return st.sampled_from(spec.choices)
    if spec.kind == "bool":
        return st.booleans()
    if spec.kind == "int":
        return st.integers(int(spec.min), int(spec.max))
    lo = -1e12 if spec.min is None else spec.min
    hi = 1e12 if spec.max is None else spec.max
    number = st.floats(lo, hi, exclude_min=spec.min_exclusive, exclude_max=spec.max_exclusive)
    if spec.kind == "float_array":
        return st.lists(number, min_size=spec.min_length, max_size=spec.max_length or 8)
    return number


@st.composite
def parameter_sets(draw, law):
    names = draw(st.lists(st.sampled_from(sorted(set(SPEC) - _SKIP)), unique=True, max_size=14))
    values = {"law": law}
    for n in names:
        values[n] = draw(value_of(SPEC[n]))
    full = {s.name: s.default for s in SPECS}
    full.update(values)
    assume(check(full) is None)
    return values


def assert_finite_law(law):
    """No infinity anywhere in the law's attributes or state; NaN only where documented: the
    interval of a sample without one (``dt``), and anything before the first valid sample."""
    for where in (vars(law), law.state()):
        for k, v in where.items():
            if isinstance(v, float):
                assert not math.isinf(v), (k, v)
                assert not (law.samples and math.isnan(v) and k != "dt"), (k, law.state())


@given(data=st.data(), name=st.sampled_from(sorted(LAW_CLASSES)), events=samples)
@SETTINGS
def test_any_samples_give_a_finite_p_within_the_limits_on_every_law(data, name, events):
    values = data.draw(parameter_sets(name))
    law = make_law(values)
    for t, q in stamps_and_queues(events):
        p = law.update(t, q)
        assert isinstance(p, float) and math.isfinite(p)
        assert law.p_min <= p <= law.p_max, (p, law.p_min, law.p_max)
        assert_finite_law(law)


@given(data=st.data(), name=st.sampled_from(sorted(LAW_CLASSES)), events=samples,
       arrivals=st.lists(st.floats(0.0, 5000.0), min_size=60, max_size=60),
       takeover=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(0.0, 1.0)))
@SETTINGS
def test_the_supervised_law_keeps_the_promise(data, name, events, arrivals, takeover):
    values = data.draw(parameter_sets(name))
    sup = LawSupervisor(make_law(values))
    if takeover is not None:
        sup.offer_takeover({"p": takeover, "samples": 10.0})
    lo, hi = sup.law.p_min, sup.law.p_max
    for k, (t, q) in enumerate(stamps_and_queues(events)):
        p = sup.answer(t, q, k + 1)
        sup.answered(arrivals[k], 0.0, 1e-4)
        assert math.isfinite(p) and lo <= p <= hi
        stale = sup.check_stale(arrivals[k] + arrivals[-1 - k])
        assert stale is None or (math.isfinite(stale) and lo <= stale <= hi)
        for key, v in sup.state().items():
            assert not (isinstance(v, float) and math.isinf(v)), key
    assert sup.lost_samples == 0


# -- parameter sets: all or nothing ------------------------------------------------------
def any_value(spec):
    """Admissible values, out-of-range ones, non-finite ones and wrong types."""
    return st.one_of(value_of(spec), st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([-1e308, 1e308, -1, 0, 2, True, "x", None, [1.0]]))


@st.composite
def change_sets(draw):
    names = draw(st.lists(st.sampled_from(sorted(SPEC)), unique=True, min_size=1, max_size=6))
    changes = {n: draw(any_value(SPEC[n])) for n in names}
    if draw(st.booleans()):
        changes[draw(st.sampled_from(["kpp", "pie.alfa", "use_sim_time"]))] = 1.0
    return changes


@given(name=st.sampled_from(sorted(LAW_CLASSES)), changes=change_sets(),
       events=st.lists(st.tuples(st.floats(1e-3, 0.05), st.floats(0.0, 500.0)), min_size=4,
                       max_size=30))
@SETTINGS
def test_a_parameter_set_applies_entirely_or_changes_nothing(name, changes, events):
    base = {"law": name, "kp": 2e-3, "ki": 1e-3, "kd": 5e-4, "pie.target": 0.1,
            "red.min_th": 20.0, "red.max_th": 150.0}
    law, twin = make_law(base), make_law(base)
    t = 1.0
    half = len(events) // 2
    for dt, q in events[:half]:
        t += dt
        assert law.update(t, q) == twin.update(t, q)
    before = dict(law.values)
    try:
        law.set_params(changes)
    except ParameterError as exc:
        assert str(exc)                                    # a reason, naming the value
        assert law.values == before
        for dt, q in events[half:]:                        # and the law goes on unchanged
            t += dt
            assert law.update(t, q) == twin.update(t, q)
        return
    applied = {k: v for k, v in changes.items() if k != "use_sim_time"}
    for k, v in applied.items():
        assert (law.values[k] == v or (isinstance(v, int) and law.values[k] == float(v))
                or (isinstance(v, list) and law.values[k] == tuple(v)))   # arrays are stored as tuples
    assert {k: v for k, v in law.values.items() if k not in applied} == \
        {k: v for k, v in before.items() if k not in applied}
    twin.set_params(changes)                               # the same set, the same law
    for dt, q in events[half:]:
        t += dt
        assert law.update(t, q) == twin.update(t, q)
