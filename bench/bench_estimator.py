"""Cost of the online network estimator per telemetry sample (issue 17), beside the PID's.

    scripts/isolated .venv/bin/python bench/bench_estimator.py [--samples 6000] [--rounds 7] [--no-adapt]

The estimator runs in the tuner at the telemetry rate (100 Hz: one update per 10 ms
sample).  This times, per sample, over the telemetry of a closed-loop run of the paper's
example (fluid plant, the PID with its default gains, 60 s), in interleaved rounds:

- ``update``: ``NetworkEstimator.update(NetworkObservation.from_telemetry(row))``, what
  the tuner will do with each telemetry message once it is parsed (``from_telemetry``
  included);
- ``update + values``: and the key/values of ``~/network_estimate`` (if it publishes every
  sample);
- the reference, in the same rounds: the PID's ``law.update(t, q)`` and ``law.state()``,
  what the controller computes per sample.

It prints the best and the median of the rounds and the ratio estimator / PID per round
(median and range), and records the figure for ``make bench`` (bench/summary.py).

Then (unless ``--no-adapt``) the tuner's CPU per telemetry sample with ``adapt`` on (the
Notes of issue 17): a closed loop of the step scenario (config/steps.yaml, fluid plant,
``--adapt-duration`` s) in which :class:`aqm_tuner.selftune.SelfTuner` does what the tuner
node does with it, and only its calls are timed: ``observe`` of every telemetry sample and
the decisions every ``retune.period`` (the guard's certificate of the live gains, the
policy), per sample; the retunes' designs (in the tuner's design thread, not per sample) are
timed apart, per retune.  The reference is the PID's update + state on the same samples, in
the same loop; the rounds are repeated (median, range).  The
machine is shared: the ratio is the figure that means something, the microseconds are
this machine's at its load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from summary import record  # noqa: E402

#: the figure's target: 1 % of the 10 ms sample period
TARGET_US = 100.0


def telemetry_rows(samples: int) -> list[dict]:
    """Telemetry of the loop, with the observation contract's keys as the fluid model
    publishes them."""
    from aqm_pid_controller.registry import make_law
    from aqm_plant.simulator import PlantSimulator

    sim = PlantSimulator({"N": 40.0, "C": 250.0, "Tp": 0.3})
    law = make_law({})
    rows = []
    for _ in range(samples):
        s = sim.sample()
        rows.append(s)
        sim.set_mark_probability(law.update(s["t"], s["q"]))
        sim.advance()
    return rows


def _per_sample(fn, n: int) -> tuple[float, float]:
    """(wall, CPU) microseconds per sample of ``fn()`` over n samples."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return (time.perf_counter() - w0) / n * 1e6, (time.process_time() - c0) / n * 1e6


def time_estimator(rows, with_values: bool) -> tuple[float, float]:
    from aqm_tuner.estimator import NetworkEstimator, NetworkObservation

    est = NetworkEstimator()
    update, obs = est.update, NetworkObservation.from_telemetry

    def loop():
        if with_values:
            for r in rows:
                update(obs(r)).values()
        else:
            for r in rows:
                update(obs(r))
    return _per_sample(loop, len(rows))


def time_pid(rows) -> tuple[float, float]:
    from aqm_pid_controller.registry import make_law

    law = make_law({})
    update, state = law.update, law.state
    pairs = [(r["t"], r["q"]) for r in rows]

    def loop():
        for t, q in pairs:
            update(t, q)
            state()
    return _per_sample(loop, len(rows))


def time_tuner_adapt(duration: float) -> dict[str, float]:
    """One closed loop of the step scenario with the tuner's self-tuning (as
    :func:`aqm_bringup.closed_loop.simulate` runs it): CPU microseconds per telemetry sample of
    ``SelfTuner.observe`` and of its decisions, of the PID's update + state, the CPU seconds per
    retune design, and the counts."""
    from aqm_bringup.stack_config import find_config, load_stack_config
    from aqm_common.timeutil import ns_to_sec
    from aqm_pid_controller.registry import make_law
    from aqm_plant.simulator import PlantSimulator
    from aqm_tuner.design import design
    from aqm_tuner.params import controller_values, design_inputs
    from aqm_tuner.selftune import SelfTuner, told_network

    config = load_stack_config(find_config("steps.yaml"), {"aqm_plant": {"duration": float(duration)},
                                                          "aqm_tuner": {"adapt": True}})
    tuner = config.tuner
    result = design(**design_inputs(tuner)).to_dict()
    law = make_law({**config.controller, **controller_values(result, tuner)})
    sim = PlantSimulator(config.plant)
    st = SelfTuner(tuner)
    st.designed(result, tuner)
    clock = time.process_time
    cpu = {"observe": 0.0, "decide": 0.0, "design": 0.0, "pid": 0.0}
    samples = decisions = retunes = 0
    while not sim.finished:
        t_ns = sim.t_ns
        c0 = clock()
        due = st.due(t_ns)
        d = st.decide(told_network(tuner), tuner["q0"], t_ns) if due else None
        cpu["decide"] += clock() - c0
        decisions += bool(due)
        if d is not None and d.retunes:
            request = d.request_values(tuner)
            c0 = clock()
            new = design(**design_inputs(request), previous=result).to_dict()
            cpu["design"] += clock() - c0
            c0 = clock()
            st.designed(new, request)
            cpu["decide"] += clock() - c0
            law.set_params(controller_values(new, request))
            result, retunes = new, retunes + 1
        sample = sim.sample()
        c0 = clock()
        p = law.update(ns_to_sec(t_ns), sample["q"])
        law.state()
        c1 = clock()
        st.observe(sample)
        cpu["observe"] += clock() - c1
        cpu["pid"] += c1 - c0
        sim.set_mark_probability(p, law.marking)
        sim.advance()
        samples += 1
    return {"observe": cpu["observe"] / samples * 1e6, "decide": cpu["decide"] / samples * 1e6,
            "tuner": (cpu["observe"] + cpu["decide"]) / samples * 1e6, "pid": cpu["pid"] / samples * 1e6,
            "design_s": cpu["design"] / retunes if retunes else float("nan"), "samples": samples,
            "decisions": decisions, "retunes": retunes}


def report_tuner_adapt(duration: float, rounds: int) -> None:
    """Print and record :func:`time_tuner_adapt` over ``rounds`` rounds (median, range)."""
    runs = [time_tuner_adapt(duration) for _ in range(rounds)]
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    ratios = [r["tuner"] / r["pid"] for r in runs]
    print(f"\nthe tuner with adapt on, per telemetry sample: the step scenario (fluid, {duration:g} s, "
          f"{runs[0]['samples']} samples, {runs[0]['decisions']} decisions, {runs[0]['retunes']} retunes) "
          f"x {rounds} rounds (load average {os.getloadavg()[0]:.1f})")
    print("| what | CPU median [us/sample] | range [us/sample] |")
    print("|---|---:|---:|")
    for k, name in (("observe", "SelfTuner.observe (the estimator)"), ("decide", "decisions (guard, policy)"),
                    ("tuner", "the tuner's self-tuning, in all"), ("pid", "PID update + state")):
        print(f"| {name} | {med[k]:.1f} | {min(r[k] for r in runs):.1f} .. {max(r[k] for r in runs):.1f} |")
    print(f"a retune's design (design thread): {med['design_s'] * 1e3:.0f} ms CPU median; ratio tuner / PID "
          f"per round: median {statistics.median(ratios):.2f} (range {min(ratios):.2f} .. {max(ratios):.2f}); "
          f"at 100 Hz the tuner's self-tuning takes {med['tuner'] / 1e4:.2%} of a core")
    record("tuner with adapt on per telemetry sample, CPU (issue 17)", med["tuner"], "µs", TARGET_US,
           reference="the PID's update + state per sample (CPU)", reference_value=med["pid"],
           note=f"observe {med['observe']:.1f} + decisions {med['decide']:.1f} µs; {runs[0]['retunes']} "
                f"retunes of {med['design_s'] * 1e3:.0f} ms each, apart; ratio {statistics.median(ratios):.2f}",
           bench="estimator")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6000)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--no-adapt", action="store_true", help="skip the tuner's CPU per sample with adapt on")
    ap.add_argument("--adapt-duration", type=float, default=240.0, help="simulated seconds of that loop")
    ap.add_argument("--adapt-rounds", type=int, default=3)
    args = ap.parse_args(argv)
    rows = telemetry_rows(args.samples)
    runs = {"update": [], "update + values": [], "PID update + state": []}
    for _ in range(args.rounds):
        runs["update"].append(time_estimator(rows, False))
        runs["update + values"].append(time_estimator(rows, True))
        runs["PID update + state"].append(time_pid(rows))
    ratios = [a[1] / b[1] for a, b in zip(runs["update"], runs["PID update + state"])]
    print(f"estimator per telemetry sample, {args.samples} samples x {args.rounds} interleaved rounds "
          f"(load average {os.getloadavg()[0]:.1f})")
    print("| what | CPU best [us] | CPU median [us] | CPU worst [us] | wall median [us] |")
    print("|---|---:|---:|---:|---:|")
    for name, v in runs.items():
        cpu = [c for _, c in v]
        print(f"| {name} | {min(cpu):.1f} | {statistics.median(cpu):.1f} | {max(cpu):.1f} | "
              f"{statistics.median(w for w, _ in v):.1f} |")
    cpu_update = statistics.median(c for _, c in runs["update"])
    print(f"ratio update / PID (CPU) per round: median {statistics.median(ratios):.2f} "
          f"(range {min(ratios):.2f} .. {max(ratios):.2f}); at 100 Hz the median update takes "
          f"{cpu_update / 1e4:.2%} of a core")
    record("estimator update per telemetry sample, CPU (issue 17)", cpu_update, "µs",
           TARGET_US, reference="the PID's update + state per sample (CPU)",
           reference_value=statistics.median(c for _, c in runs["PID update + state"]),
           note=f"ratio {statistics.median(ratios):.2f} ({min(ratios):.2f}..{max(ratios):.2f}); "
                "target: 1 % of a 10 ms sample", bench="estimator")
    if not args.no_adapt:
        report_tuner_adapt(args.adapt_duration, args.adapt_rounds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
