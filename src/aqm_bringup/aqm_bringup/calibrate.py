"""``aqm calibrate``: the plant's gain, delay and noise measured in closed loop, written to a file.

The experiment (docs/tuning.md, section 16), on any plant model (the packet plant by
default when ns-3 is installed, else the per-flow model):

1. the loop is closed by the tuner's design for the network, its three gains scaled
   by ``--pid-scale`` (default 1/3: a loop of low gain, see below), and settles from
   an empty queue for ``--settle`` s;
2. an unexcited stretch of ``--equilibrium`` s (default one period) measures the
   equilibrium: the mean p that holds the queue at q0 (the static gain factor
   p0 / p, one route) and the excitation's scale;
3. an odd multisine (:func:`aqm_tuner.identify.odd_multisine`) of rms
   ``--amplitude`` x that p is added to the controller's p; ``--discard`` periods
   let the transient pass, then ``--periods`` periods are measured.

Meanwhile the router measures the network itself (:mod:`aqm_bringup.calibrate_network`:
:class:`aqm_tuner.estimator.NetworkEstimator` on what a router observes: C from what its
link serves while busy, N from the flows it sees, Tp from passive RTT samples less the
queueing delay), over the unexcited and the measured stretch.  The network the tuner is
told (``--N --C --Tp --q0``, or a stack config's tuner section, ``--config``) designs the
experiment's controller and plans the excitation; the plant may run another one (a
config's plant section, ``--set aqm_plant.N=...``), as a real one does.  The fits are
relative to the fluid model of the network the router measured.

From q and p the joint input-output estimate gives the plant's frequency response
at the excited lines with 95 % intervals, the fluid model's linearisation is fitted
to it (the gain factor and the extra delay; and with the TCP pole free), and the
queue's noise is what is left of q when the periodic response is removed
(:mod:`aqm_tuner.identify`).  The result is a calibration file
(:mod:`aqm_tuner.calibration`, read back and checked before it is written) and a Bode
figure: the fluid model, the fitted models, the measured lines with their intervals.

Why the gains are scaled down: the closed-loop estimate's relative error at a line is
|v| |1 + P C| / (|P| |r|) (v the queue noise, r the excitation), so the loop gain
|P C| multiplies the noise where it is large, at the low frequencies that carry the
static gain.  A third of the design's gains keeps the loop stable with a gain margin
of 4 to 15 on the fluid model (and for a real gain up to twice the fluid one) and
divides |P C| at the lowest line by about three.

The data side is :class:`CalibrationData`, made from a :class:`aqm_bringup.trace.Trace`
(the in-process experiment's; a recording read by :func:`aqm_bringup.trace.trace_from_mcap`
has the same columns) by :func:`data_from_trace`, given the excitation and when it
started.  Every refused flag is one line naming the value and its range (exit 2);
Ctrl-C exits 130 and leaves no file half-written (each is written to a temporary
name and renamed when complete).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from aqm_common.interfaces import PLANT_NODE, TUNER_NODE
from aqm_common.jsonutil import dumps
from aqm_common.params import ParameterError, ParamSpec, validate
from aqm_common.text import fmt, table

__all__ = ["FLAGS", "CalibrationData", "data_from_trace", "Plan", "plan_experiment", "run_experiment",
           "analyse", "plot_calibration", "fit_doubts", "add_arguments", "run"]

#: a fit is doubted when its gain factor's 95 % interval is wider than this share of the value on
#: either side, or when it and the equilibrium's gain factor (the independent route) differ by more
#: than AGREEMENT (issue 16's criterion for the two routes)
WIDTH, AGREEMENT = 0.25, 0.10

#: the experiment's flags: their defaults and ranges (0 for period, omega_max and equilibrium:
#: chosen from the network, see :func:`plan_experiment`)
FLAGS = {s.name: s for s in [
    ParamSpec("periods", 16, "measured periods of the excitation", min=2, max=10_000),
    ParamSpec("discard", 1, "excited periods discarded before the measured ones (the transient)",
              min=1, max=100),
    ParamSpec("period", 0.0, "period of the excitation (0: 10 pi / z, z = 2N/(R0^2 C) the fluid "
              "model's TCP pole, rounded to a whole second)", "s", min=0.0, max=3600.0),
    ParamSpec("lines", 8, "excited lines (odd harmonics, log-spaced)", min=2, max=64),
    ParamSpec("omega_max", 0.0, "highest excited frequency (0: 2.5 / R0, the band where the "
              "designs' margins are decided)", "rad/s", min=0.0, max=1e3),
    ParamSpec("amplitude", 0.2, "rms of the excitation over the equilibrium p", min=0.0,
              min_exclusive=True, max=0.5),
    ParamSpec("settle", 40.0, "closed-loop start-up from the empty queue before the equilibrium "
              "stretch", "s", min=0.0, max=1e5),
    ParamSpec("equilibrium", 0.0, "unexcited stretch that measures the equilibrium p (0: one period)",
              "s", min=0.0, max=1e5),
    ParamSpec("pid_scale", 1.0 / 3.0, "the tuner's Kp, Ki, Kd times this during the experiment", min=0.0,
              min_exclusive=True, max=1.0),
]}
#: the longest experiment, in samples
MAX_SAMPLES = 10_000_000
#: the network flags (the tuner's parameter specs) and their defaults: the paper's real plant
NETWORK_FLAGS = ("N", "C", "Tp", "q0")
NETWORK_DEFAULTS = {"N": 40.0, "C": 250.0, "Tp": 0.3, "q0": 100.0}


# ---------------------------------------------------------------------------- the data side
@dataclass(frozen=True)
class CalibrationData:
    """What the estimate needs of a run: the measured periods and the unexcited stretch.

    ``q`` [packets] and ``p`` (the marking probability in force, excitation included)
    hold M whole periods of ``excitation``, sample 0 at its phase 0; ``q_eq``, ``p_eq``
    the unexcited stretch; ``clamped``: samples where p + excitation left [0, 1].
    """

    excitation: Any
    q: np.ndarray
    p: np.ndarray
    q_eq: np.ndarray
    p_eq: np.ndarray
    clamped: int = 0

    @property
    def periods(self) -> int:
        return self.q.size // self.excitation.period_samples


def data_from_trace(trace, excitation, excitation_start: float, *, discard: int,
                    equilibrium: tuple[float, float], periods: int | None = None) -> CalibrationData:
    """The :class:`CalibrationData` of a run's :class:`~aqm_bringup.trace.Trace` (columns ``t``, ``q``, ``p``).

    ``excitation_start`` [s]: the sample time at which the excitation's phase 0 was
    applied; the measured periods start ``discard`` periods later (``periods`` of them,
    default as many whole ones as the trace holds); ``equilibrium`` = (start, end) [s]
    of the unexcited stretch.  A trace whose samples are not one sample period apart
    (a lost sample) is refused: the periods would not line up with the excitation.
    """
    t = np.asarray(trace["t"], dtype=float)
    T = excitation.sample_period
    if t.size < 2 or not np.allclose(np.diff(t), T, rtol=0.0, atol=1e-6 * T):
        bad = np.flatnonzero(~np.isclose(np.diff(t), T, rtol=0.0, atol=1e-6 * T))
        where = f" (first at t = {t[bad[0]]:g} s)" if bad.size else ""
        raise ParameterError(f"the trace's samples are not {T:g} s apart{where}: the periods of the "
                             "excitation would not line up (a lost or repeated sample)")
    q = np.asarray(trace["q"], dtype=float)
    p = np.asarray(trace["p"], dtype=float)
    n = excitation.period_samples
    k0 = int(round((excitation_start - t[0]) / T)) + discard * n
    have = (t.size - k0) // n
    M = have if periods is None else int(periods)
    if k0 < 0 or have < 2 or M > have:
        raise ParameterError(f"the trace holds {max(have, 0)} whole periods of {excitation.period:g} s after "
                             f"t = {t[0] + max(k0, 0) * T:g} s: {M if periods else 2} are needed")
    e0, e1 = (int(round((x - t[0]) / T)) for x in equilibrium)
    if not (0 <= e0 < e1 <= t.size) or e1 - e0 < 10:
        raise ParameterError(f"the equilibrium stretch [{equilibrium[0]:g}, {equilibrium[1]:g}] s is not "
                             f"inside the trace ([{t[0]:g}, {t[-1]:g}] s) or holds fewer than 10 samples")
    sel = slice(k0, k0 + M * n)
    clamped = int(trace["clamped"][sel].sum()) if "clamped" in trace else 0
    return CalibrationData(excitation, q[sel].copy(), p[sel].copy(), q[e0:e1].copy(), p[e0:e1].copy(),
                           clamped)


# ---------------------------------------------------------------------------- the experiment
@dataclass(frozen=True)
class Plan:
    """The experiment's choices, every one checked: the three nodes' values and the timing."""

    values: dict             # node -> parameter values (validated stack config)
    controller: dict         # the law's values during the experiment
    rule: str                # how the controller was made
    network: tuple           # N, C, Tp, q0: the network the tuner is told
    sample_period: float
    settle: float
    equilibrium: float
    period: float
    periods: int
    discard: int
    lines: int
    omega_max: float
    amplitude: float
    config: str | None = None    # the stack config it was read from, if any

    @property
    def plant_network(self) -> tuple:
        """(N, C, Tp) the simulated plant runs (for comparison only: a real plant has none)."""
        pl = self.values[PLANT_NODE]
        return tuple(float(pl[k]) for k in ("N", "C", "Tp"))

    @property
    def samples(self) -> int:
        T = self.sample_period
        return int(round((self.settle + self.equilibrium) / T)) + int(round(self.period / T)) * (
            self.periods + self.discard)

    @property
    def duration(self) -> float:
        return self.samples * self.sample_period


def plan_experiment(options: Mapping[str, Any], overrides: Sequence = ()) -> Plan:
    """The checked :class:`Plan` of the flags (``options``: :data:`FLAGS` names, the network,
    ``model``, ``seed``) and ``--set`` overrides; ParameterError naming a refused value."""
    from aqm_tuner.linear_model import loop_model

    from .closed_loop import tuned_controller_values
    from .stack_config import load_stack_config

    from .stack_config import find_config

    opts = {name: validate(spec, options.get(name, spec.default)) for name, spec in FLAGS.items()}
    path = options.get("config")
    # the network of the flags (without a config: the defaults) is the tuner's and the plant's; a
    # config's sections are the network the tuner is told and the one the plant runs
    net = {k: options.get(k) for k in NETWORK_FLAGS}
    if path is None:
        net = {k: NETWORK_DEFAULTS[k] if v is None else v for k, v in net.items()}
    items = [(f"--{k}", f"{node}.{k}={v!r}") for node in (PLANT_NODE, TUNER_NODE) for k, v in net.items()
             if v is not None and not (node == PLANT_NODE and k == "q0")]
    items += [(f"--model {options['model']}", f"{PLANT_NODE}.model={options['model']}"),
              (f"--seed {options['seed']}", f"{PLANT_NODE}.seed={int(options['seed'])}"),
              ("(run as long as the experiment)", f"{PLANT_NODE}.duration=0.0"),
              ("(the tuner designs at start)", f"{TUNER_NODE}.auto_push=true")]
    items += [(f"--set {text}", text) for text in overrides]
    config = load_stack_config(find_config(path) if path is not None else None, items)
    net = {k: float(config.tuner[k]) for k in NETWORK_FLAGS}
    T = float(config.plant["sample_period"])
    if config.tuner["sample_period"] != T:      # the tuner designs for the loop that runs
        config.values[TUNER_NODE]["sample_period"] = T
    try:
        lm = loop_model(*net.values(), sample_period=T)
    except ValueError as exc:
        raise ParameterError(f"{exc} (the network of aqm calibrate)") from None
    op = lm.op
    ctl, _ = tuned_controller_values(config)
    scale = opts["pid_scale"]
    for k in ("kp", "ki", "kd"):
        ctl[k] = float(ctl[k]) * scale
    rule = (f"the tuner's design for N = {op.N:g}, C = {op.C:g}, Tp = {op.Tp:g}, q0 = {op.q0:g} "
            f"(T = {T:g} s), its gains x {scale:.4g}")
    z = 2.0 * op.N / (op.R0 ** 2 * op.C)
    period = float(opts["period"] or max(round(10.0 * math.pi / z), 1.0))
    n = int(round(period / T))
    if abs(n * T - period) > 1e-9 * period:
        raise ParameterError(f"--period = {period!r} s is not a whole number of sample_period = {T:g} s")
    omega_max = opts["omega_max"] or 2.5 / op.R0
    omega_max = min(omega_max, math.pi / T)
    w1 = 2 * math.pi / period
    odd = len(range(1, int(omega_max / w1 + 1e-9) + 1, 2))
    if odd < opts["lines"]:
        raise ParameterError(f"--lines = {opts['lines']} is out of range: must be <= {odd}, the odd "
                             f"harmonics of 2 pi / {period:g} s below omega_max = {omega_max:.4g} rad/s "
                             "(a longer --period or a higher --omega-max makes room)")
    plan = Plan(config.values, ctl, rule, tuple(float(v) for v in net.values()), T, opts["settle"],
                opts["equilibrium"] or period, float(period), opts["periods"], opts["discard"], opts["lines"],
                float(omega_max), opts["amplitude"], None if path is None else str(path))
    if plan.samples > MAX_SAMPLES:
        raise ParameterError(f"the experiment would last {plan.duration:g} s = {plan.samples} samples: "
                             f"must be <= {MAX_SAMPLES} samples (fewer --periods, a shorter --period)")
    return plan


def run_experiment(plan: Plan, progress: Callable[[float, float], None] | None = None,
                   delay_samples: int = 0):
    """Run the experiment in-process; returns ``(trace, excitation, excitation_start [s], keys)``.

    The trace's columns: ``t``, ``q``, ``p`` (the controller's p plus the excitation, as
    the estimate sees it), ``r``, ``u`` (the controller's own output), ``clamped`` (1
    where p + r left [0, 1]) and the router's observations of each sample
    (:data:`aqm_bringup.calibrate_network.OBSERVATION_COLUMNS`); ``keys``: what each
    observation key was made of (:attr:`aqm_bringup.calibrate_network.RouterView.keys`).  ``delay_samples``: the router applies each p that many
    samples later (a known latency between the controller and the plant, which the fit
    finds as extra delay; 0 in ``aqm calibrate``).  ``progress(t, duration)`` is called
    at the start and then every 10 s of wall time.
    """
    from aqm_pid_controller.registry import make_law
    from aqm_plant.simulator import PlantSimulator
    from aqm_tuner.identify import odd_multisine

    from .calibrate_network import RouterView, observation_columns
    from .trace import Trace

    T = plan.sample_period
    sim = PlantSimulator(plan.values[PLANT_NODE])
    router = RouterView(T)
    observations = []
    law = make_law(plan.controller)
    n_total = plan.samples
    k_eq = int(round(plan.settle / T))
    k_ex = k_eq + int(round(plan.equilibrium / T))
    cols = {k: np.zeros(n_total) for k in ("t", "q", "p", "r", "u", "clamped")}
    excitation, r = None, None
    pending = [float(plan.controller.get("p_ff", 0.0))] * delay_samples     # p on its way to the router
    next_report = time.monotonic()
    for k in range(n_total):
        if k == k_ex:             # the equilibrium p sets the excitation's scale
            p_eq = float(np.mean(cols["p"][k_eq:k_ex]))
            if not p_eq > 0:
                raise ParameterError("the loop held p = 0 over the equilibrium stretch: the queue never "
                                     "reached q0 (a plant this controller cannot load?)")
            excitation = odd_multisine(T, plan.period, plan.omega_max, plan.lines, plan.amplitude * p_eq,
                                       seed=int(plan.values[PLANT_NODE]["seed"]))
            r = excitation.signal()
        s = sim.sample()
        observations.append(router.observe(s))
        u = law.update(s["t"], s["q"])
        rk = r[(k - k_ex) % r.size] if r is not None else 0.0
        p = u + rk
        clamped = not 0.0 <= p <= 1.0
        p = min(max(p, 0.0), 1.0)
        if delay_samples:
            pending.append(p)
            sim.set_mark_probability(pending.pop(0), law.marking)
        else:
            sim.set_mark_probability(p, law.marking)
        for key, v in (("t", s["t"]), ("q", s["q"]), ("p", p), ("r", rk), ("u", u), ("clamped", clamped)):
            cols[key][k] = v
        sim.advance()
        if progress is not None and time.monotonic() >= next_report:
            progress(s["t"], plan.duration)
            next_report = time.monotonic() + 10.0
    cols.update(observation_columns(observations))
    return Trace(cols), excitation, k_ex * T, dict(router.keys)


def measure(trace, plan: Plan, keys: Mapping[str, str]) -> dict:
    """The network as the router measured it from the equilibrium stretch to the end of the trace
    (:func:`aqm_bringup.calibrate_network.measure_network`)."""
    from .calibrate_network import measure_network

    start = int(round(plan.settle / plan.sample_period))
    return measure_network(trace.columns, start, len(trace), keys)


# ---------------------------------------------------------------------------- the estimate
def analyse(data: CalibrationData, plan: Plan, *, measured: Mapping | None = None,
            software: Mapping[str, str] | None = None):
    """The :class:`aqm_tuner.calibration.Calibration` of a run (checked as a file is).

    ``measured``: the network the router measured (:func:`measure`), to which the fits are
    relative (the file's ``network``; version 2); None: the told network (a version 1 file).
    """
    from aqm_plant.params import PLANT_PARAMS
    from aqm_tuner.calibration import make_calibration
    from aqm_tuner.identify import closed_loop_response, fit_plant, queue_noise
    from aqm_tuner.linear_model import operating_point

    network = plan.network if measured is None else (
        *(float(measured[k].value) for k in ("N", "C", "Tp")), plan.network[3])
    try:
        op = operating_point(*network)
    except ValueError as exc:
        raise ParameterError(f"the network the router measured has no fluid model: {exc}") from None
    hold = plan.sample_period / 2.0            # the zero-order hold of the sampled loop
    frf = closed_loop_response(data.q, data.p, data.excitation)
    # the equilibrium's mean p and its standard error from 10 batch means
    means = np.array([b.mean() for b in np.array_split(data.p_eq, 10)])
    plant = plan.values[PLANT_NODE]
    defaults = {s.name: s.default for s in PLANT_PARAMS}
    return make_calibration(
        network=network, told=plan.network, measured=measured,
        plant_network=plan.plant_network if measured is not None else None,
        model=plant["model"], seed=int(plant["seed"]), frf=frf,
        fit=fit_plant(frf, op, hold=hold),
        pole_fit=fit_plant(frf, op, hold=hold, free=("gain_factor", "pole_factor", "extra_delay")),
        noise=queue_noise(data.q, data.excitation.period_samples), excitation=data.excitation,
        relative_rms=plan.amplitude, sample_period=plan.sample_period, hold=hold,
        equilibrium_p=(float(np.mean(data.p_eq)), float(np.std(means, ddof=1) / math.sqrt(means.size)),
                       means.size - 1),
        equilibrium_q=float(np.mean(data.q_eq)),
        controller={**{k: plan.controller[k] for k in ("kp", "ki", "kd", "p_ff", "q_ref", "derivative_filter_tc")},
                    "rule": plan.rule},
        experiment={"settle": plan.settle, "equilibrium": plan.equilibrium, "duration": plan.duration,
                    "discarded_periods": plan.discard, "clamped_samples": data.clamped},
        software=software or _software(), created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        plant_parameters={k: v for k, v in plant.items()
                          if k not in ("N", "C", "Tp", "model", "seed", "duration")
                          and dumps(v) != dumps(defaults.get(k))})


def _software() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    from .compare_report import versions

    out = dict(versions())
    try:
        out["aqm_tuner"] = version("aqm_tuner")
    except PackageNotFoundError:
        pass
    return out


# ---------------------------------------------------------------------------- the figure
def plot_calibration(calibrations: Sequence, path: str | os.PathLike) -> Path:
    """The Bode figure of one network: the fluid model, each calibration's fitted models and its
    measured lines with their 95 % intervals (magnitude [packets per unit p] and phase [deg])."""
    from aqm_tuner.identify import plant_response

    from .loop_figures import _pyplot

    plt = _pyplot()
    first = calibrations[0]
    op = first.operating_point
    lo = min(float(c.frequency_response.omega.min()) for c in calibrations) / 2
    hi = max(float(c.frequency_response.omega.max()) for c in calibrations) * 2
    w = np.geomspace(lo, hi, 400)
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8.5, 7.5), sharex=True)

    def phase_deg(G, ref):           # the phase of G on the branch of the reference's unwrapped phase
        return np.degrees(np.unwrap(np.angle(ref)) + np.angle(G / ref))

    fluid = plant_response(op, w, hold=first.hold)
    ax_m.loglog(w, np.abs(fluid), "k-", lw=1.4, label="fluid model (the tuner's linearisation)")
    ax_p.semilogx(w, np.degrees(np.unwrap(np.angle(fluid))), "k-", lw=1.4)
    mags, phases = [np.abs(fluid)], [np.degrees(np.unwrap(np.angle(fluid)))]
    for i, c in enumerate(calibrations):
        colour = f"C{i}"
        frf = c.frequency_response
        fit = plant_response(op, w, hold=c.hold, gain_factor=c.gain_factor.value,
                             extra_delay=c.fit_delay.value)
        pole = plant_response(op, w, hold=c.hold, **{k: c.pole_fit[k].value for k in
                                                     ("gain_factor", "pole_factor", "extra_delay")})
        ax_m.loglog(w, np.abs(fit), "--", color=colour, lw=1.1,
                    label=f"{c.model}: gain factor {c.gain_factor.value:.3g}, extra delay "
                          f"{c.fit_delay.value * 1e3:.3g} ms")
        ax_m.loglog(w, np.abs(pole), ":", color=colour, lw=1.1,
                    label=f"{c.model}, TCP pole free: gain {c.pole_fit['gain_factor'].value:.3g}, pole "
                          f"{c.pole_fit['pole_factor'].value:.3g}")
        ax_p.semilogx(w, phase_deg(fit, fluid), "--", color=colour, lw=1.1)
        ax_p.semilogx(w, phase_deg(pole, fluid), ":", color=colour, lw=1.1)
        mags += [np.abs(fit), np.abs(pole)]
        phases += [phase_deg(fit, fluid), phase_deg(pole, fluid)]
        mag = np.abs(frf.response)
        m_lo, m_hi = frf.magnitude_interval()
        ref = plant_response(op, frf.omega, hold=c.hold)
        ph = phase_deg(frf.response, ref)
        p_lo, p_hi = frf.phase_interval()
        half = np.degrees(0.5 * (p_hi - p_lo))
        x = frf.omega * (1.0 + 0.04 * i)          # side by side where calibrations share the lines
        ax_m.errorbar(x, mag, yerr=[mag - np.maximum(m_lo, 1e-3 * mag), m_hi - mag], fmt="o",
                      color=colour, ms=4, capsize=3,
                      label=f"{c.model}: measured ({frf.periods} periods, 95 % intervals)")
        ax_p.errorbar(x, ph, yerr=half, fmt="o", color=colour, ms=4, capsize=3)
    # the axes follow the models; an interval wider than that is cut at the edge
    ax_m.set_ylim(0.3 * min(float(m.min()) for m in mags), 3.0 * max(float(m.max()) for m in mags))
    ax_p.set_ylim(min(float(p.min()) for p in phases) - 60.0, max(float(p.max()) for p in phases) + 60.0)
    N, C, Tp, q0 = first.network
    ax_m.set_title(f"P(jw) from p to q: N = {N:g}, C = {C:g} packets/s, Tp = {Tp:g} s, q0 = {q0:g} packets")
    ax_m.set_ylabel("|P| [packets per unit of p]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency w [rad/s]")
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return tmp


# ---------------------------------------------------------------------------- the command
def add_arguments(p: argparse.ArgumentParser, verb: str) -> None:
    from aqm_tuner.params import TUNER_PARAMS

    specs = {s.name: s for s in TUNER_PARAMS}
    g = p.add_argument_group("the network the tuner is told (and, without --config, the one the plant "
                             "runs; the router measures the network itself)")
    for k in NETWORK_FLAGS:
        g.add_argument(f"--{k}", metavar="X", help=f"{specs[k].describe()} (default {NETWORK_DEFAULTS[k]:g}, "
                                                   "or the config's)")
    g.add_argument("--config", metavar="FILE.yaml",
                   help="a stack config: its tuner section is the network the tuner is told, its plant "
                        "section the plant (e.g. config/paper_example.yaml: told N = 50, C = 300, Tp = 0.2, "
                        "the plant 40, 250, 0.3); --N ... set both")
    p.add_argument("--model", metavar="NAME",
                   help="plant model: packet (default when ns-3 is installed), flows (the default "
                        "otherwise), fluid")
    p.add_argument("--seed", metavar="INT", help="the plant's seed (default 1; also the excitation's phases)")
    p.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                   help="another parameter, e.g. --set aqm_plant.fluid_gain_scale=1.3 (repeatable)")
    g = p.add_argument_group("the experiment")
    for name, spec in FLAGS.items():
        g.add_argument("--" + name.replace("_", "-"), dest=name, metavar="X",
                       help=f"{spec.describe()} (default {spec.default:.4g})")
    p.add_argument("--out", metavar="FILE.json",
                   help="the calibration file (default results/calibrate/<model>_N<N>_C<C>_Tp<Tp>.json)")
    p.add_argument("--plot", metavar="FILE.png", help="the Bode figure (default: the file's name, .png)")
    p.add_argument("--no-plot", action="store_true", help="no figure")
    p.add_argument("--overlay", action="append", default=[], metavar="FILE.json",
                   help="also draw this calibration of the same network in the figure (repeatable)")
    p.add_argument("--record", metavar="FILE.npz",
                   help="also keep the experiment's samples (t, q, p, r, u) and its plan, for --from-record")
    p.add_argument("--from-record", metavar="FILE.npz",
                   help="analyse the samples of an earlier --record instead of running the experiment")
    p.add_argument("--show", metavar="FILE.json",
                   help="check and print a calibration file (and --plot its figure); no experiment")
    p.add_argument("--json", action="store_true", help="print the calibration file's JSON on stdout")


def _default_model() -> str:
    from aqm_plant.packet_ns3 import available

    return "packet" if available() else "flows"


def _read(raw: str | None, spec: ParamSpec, flag: str):
    from aqm_common.params import parse_value_text

    if raw is None:
        return spec.default
    try:
        value = parse_value_text(raw)
    except ParameterError as exc:
        raise ParameterError(f"{flag} {raw!r}: {exc}") from None
    try:
        return validate(spec, value)
    except ParameterError as exc:
        raise ParameterError(f"{exc} ({flag})") from None


def _options(args) -> dict[str, Any]:
    from aqm_plant.params import MODELS
    from aqm_tuner.params import TUNER_PARAMS

    specs = {s.name: s for s in TUNER_PARAMS}
    out: dict[str, Any] = {}
    errors = []
    for k in NETWORK_FLAGS:
        if getattr(args, k) is None:
            out[k] = None                    # the config's, or the default
            continue
        try:
            out[k] = float(_read(getattr(args, k), ParamSpec(k, NETWORK_DEFAULTS[k], specs[k].description,
                                                              specs[k].unit, min=specs[k].min,
                                                              min_exclusive=specs[k].min_exclusive),
                                 f"--{k}"))
        except ParameterError as exc:
            errors.append(str(exc))
    out["config"] = args.config
    for name, spec in FLAGS.items():
        try:
            out[name] = _read(getattr(args, name), spec, "--" + name.replace("_", "-"))
        except ParameterError as exc:
            errors.append(str(exc))
    model = args.model if args.model is not None else _default_model()
    if model not in MODELS:
        errors.append(f"--model = {model!r} is not allowed: must be one of {', '.join(MODELS)}")
    out["model"] = model
    try:
        out["seed"] = _read(args.seed, ParamSpec("seed", 1, "the plant's seed", min=0, max=2 ** 63 - 1),
                            "--seed")
    except ParameterError as exc:
        errors.append(str(exc))
    if errors:
        raise ParameterError("; ".join(errors))
    return out


def _load_overlays(paths: Sequence[str], network: tuple):
    from aqm_tuner.calibration import load_calibration

    out = []
    for f in paths:
        c = load_calibration(f)
        if not np.allclose(c.network, network, rtol=1e-12):
            raise ParameterError(f"--overlay {f}: its network (N, C, Tp, q0) = {c.network} is not this one, "
                                 f"{network}: one figure per network")
        out.append(c)
    return out


def _summary(c) -> str:
    """The calibration as text: the lines, the fits, the equilibrium, the noise."""
    from aqm_tuner.identify import plant_response

    frf = c.frequency_response
    m_lo, m_hi = frf.magnitude_interval()
    fluid = plant_response(c.operating_point, frf.omega, hold=c.hold)
    rows = []
    for i, w in enumerate(frf.omega):
        G = frf.response[i]
        rows.append((fmt(w, ".4g"), fmt(abs(G), ".4g"), f"[{fmt(m_lo[i], '.4g')}, {fmt(m_hi[i], '.4g')}]",
                     fmt(math.degrees(np.angle(G / fluid[i])), ".3g"), fmt(abs(fluid[i]), ".4g"),
                     fmt(abs(G) / abs(fluid[i]), ".3g"), fmt(frf.snr_q[i], ".3g"), fmt(frf.snr_p[i], ".3g")))
    N, C, Tp, q0 = c.network

    def est(e, unit="", scale=1.0, spec=".4g"):
        return (f"{fmt(e.value * scale, spec)}{unit} [{fmt(e.low * scale, spec)}, "
                f"{fmt(e.high * scale, spec)}]")

    eq = c.equilibrium
    pf = c.pole_fit
    lines = [
        f"== calibration of the {c.model} plant: N = {N:.4g}, C = {C:.4g} packets/s, Tp = {Tp:.4g} s, q0 = "
        f"{q0:g} packets (seed {c.seed}); fluid model R0 = {c.operating_point.R0:.4g} s, W0 = "
        f"{c.operating_point.W0:.4g}, p0 = {c.operating_point.p0:.4g}, K = {c.operating_point.K:.4g}",
        _networks_text(c),
        f"   excitation: odd multisine, {len(c.excitation.harmonics)} lines, period "
        f"{c.excitation.period:g} s, rms {c.excitation.rms:.3g} ({c.relative_rms:g} x the equilibrium p), "
        f"{frf.periods} periods measured; controller: {c.controller.get('rule', '')}",
        "",
        "== the frequency response (95 % intervals; phase relative to the fluid model's)",
        table(rows, header=("w [rad/s]", "|P|", "interval", "phase - fluid [deg]", "fluid |P|",
                            "ratio", "snr q", "snr p")),
        "",
        "== fitted: P = gain_factor x P_fluid x e^(-s (T/2 + extra_delay)) (95 % intervals)",
        f"   gain_factor {est(c.gain_factor)}, extra_delay {est(c.fit_delay, ' ms', 1e3, '.3g')}, "
        f"chi2 / dof = {c.fit['chi2']:.4g} / {c.fit['dof']}",
        f"   with the TCP pole free: gain_factor {est(pf['gain_factor'])}, pole_factor "
        f"{est(pf['pole_factor'])}, extra_delay {est(pf['extra_delay'], ' ms', 1e3, '.3g')}, chi2 / dof = "
        f"{pf['chi2']:.4g} / {pf['dof']}",
        f"   from the equilibrium: p = {eq['p_mean']:.4g} holds q = {eq['q_mean']:.4g} packets: gain factor "
        f"p0 / p = {est(eq['gain_factor'])} (the fit's / this: {c.gain_factor.value / eq['gain_factor'].value:.3f})",
        f"   queue noise: its {c.sample_period:g} s steps {est(c.step_rms, ' packets rms', 1.0, '.3g')} (the "
        f"design's noise_rms), a white noise of {c.noise_rms.value:.3g} packets rms; the residual's rms "
        f"{c.queue_rms:.3g} packets",
        "   design values: " + ", ".join(f"--{k.replace('_', '-')} {v:.4g}" for k, v in c.design_values().items()),
    ]
    clamped = c.experiment.get("clamped_samples", 0)
    if clamped:
        lines.append(f"   note: p + excitation left [0, 1] at {clamped} samples (clamped)")
    doubts = fit_doubts(c)
    if doubts:
        lines.append("   warning: the fit is not a usable plant description (" + "; ".join(doubts)
                     + "); the design values above are still the fit's: --gain-factor "
                     f"{eq['gain_factor'].value:.4g} --extra-delay 0 describes the plant by its equilibrium "
                     "alone (docs/tuning.md, section 16.6)")
    return "\n".join(lines)


def fit_doubts(c) -> list[str]:
    """Why the (kappa, tau) fit of calibration ``c`` should not be trusted, as text ([]: no doubt).

    Two checks, both on numbers the file holds: the gain factor's 95 % interval wider than
    :data:`WIDTH` of the value on either side, and the fit's gain factor against the
    equilibrium's (p0 / p at q0, an independent route) beyond :data:`AGREEMENT`.
    """
    g, eq = c.gain_factor, c.equilibrium["gain_factor"]
    out = []
    width = max(g.high - g.value, g.value - g.low) / g.value
    if width > WIDTH:
        out.append(f"its gain factor's 95 % interval [{g.low:.3g}, {g.high:.3g}] is +-{100 * width:.0f} % "
                   f"of {g.value:.3g}, more than {100 * WIDTH:g} %")
    ratio = g.value / eq.value
    if abs(ratio - 1.0) > AGREEMENT:
        out.append(f"its gain factor {g.value:.3g} and the equilibrium's {eq.value:.3g} differ by "
                   f"{100 * abs(ratio - 1):.0f} %, more than {100 * AGREEMENT:g} %")
    return out


def _networks_text(c) -> str:
    """Which network the calibration is relative to: the router's measurement, the told one, the plant's."""
    told = "N = {:g}, C = {:g} packets/s, Tp = {:g} s, q0 = {:g} packets".format(*c.told)
    if c.measured is None:
        return f"   the network: as told ({told}; a version {c.version} file, no measured network)"
    m = c.measured

    def est(e, spec):
        return f"{fmt(e.value, spec)} [{fmt(e.low, spec)}, {fmt(e.high, spec)}]"

    text = (f"   the network the router measured (t = {m['window'][0]:g} to {m['window'][1]:g} s): N = "
            f"{est(m['N'], '.4g')}, C = {est(m['C'], '.5g')} packets/s, Tp = {est(m['Tp'], '.4g')} s; the "
            f"tuner was told {told}")
    if c.plant_network is not None:
        text += "; the simulated plant ran N = {:g}, C = {:g} packets/s, Tp = {:g} s".format(*c.plant_network)
    return text


def _place(tmp_files: Sequence[tuple[Path, Path]]) -> None:
    """Rename the finished temporary files into place, Ctrl-C held off meanwhile."""
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
    try:
        for tmp, final in tmp_files:
            os.replace(tmp, final)
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _writable(path: Path, flag: str) -> Path:
    import tempfile

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as exc:
        raise ParameterError(f"{flag} {str(path)!r}: cannot write there: {exc.strerror or exc}") from None
    if path.is_dir():
        raise ParameterError(f"{flag} {str(path)!r} is a directory: give a file name")
    return path


def run(args) -> int:
    from aqm_tuner.calibration import load_calibration

    if args.show:
        cal = load_calibration(args.show)
        cals = [cal, *_load_overlays(args.overlay, cal.network)]
        written = []
        if args.plot and not args.no_plot:
            final = _writable(Path(args.plot), "--plot")
            written = [(plot_calibration(cals, final), final)]
            _place(written)
        if args.json:
            print(dumps(cal.to_dict()))
        else:
            print(_summary(cal))
            for _, f in written:
                print(f"   figure       {f}")
        return 0
    if args.from_record:
        trace, excitation, t_ex, plan, keys = read_record(args.from_record)
        options = {"model": plan.values[PLANT_NODE]["model"], "seed": plan.values[PLANT_NODE]["seed"]}
    else:
        options = _options(args)
        plan = plan_experiment(options, args.set)
    N, C, Tp, q0 = plan.network
    name = f"{options['model']}_N{N:g}_C{C:g}_Tp{Tp:g}"
    out = _writable(Path(args.out) if args.out else Path("results") / "calibrate" / f"{name}.json", "--out")
    fig = None if args.no_plot else _writable(Path(args.plot) if args.plot else out.with_suffix(".png"),
                                              "--plot")
    overlays = _load_overlays(args.overlay, plan.network)
    record = _writable(Path(args.record), "--record") if args.record else None
    if args.from_record:
        return _finish(args, plan, trace, excitation, t_ex, keys, out, fig, overlays, record, time.perf_counter())
    if options["model"] == "packet":
        from aqm_plant.packet_ns3 import ensure

        ensure(install_missing=True)
    say = (lambda s: print(s, file=sys.stderr, flush=True))
    ctl = plan.controller
    say(f"== aqm calibrate: {options['model']} plant, N = {N:g}, C = {C:g} packets/s, Tp = {Tp:g} s, "
        f"q0 = {q0:g} packets (seed {options['seed']})")
    say(f"   controller: {plan.rule}: Kp = {ctl['kp']:.4g}, Ki = {ctl['ki']:.4g}, Kd = {ctl['kd']:.4g}")
    say(f"   experiment: {plan.settle:g} s start-up, {plan.equilibrium:g} s unexcited, then {plan.lines} lines "
        f"up to {plan.omega_max:.3g} rad/s, period {plan.period:g} s, {plan.discard} + {plan.periods} "
        f"periods, rms {plan.amplitude:g} x the equilibrium p: {plan.duration:g} s simulated")
    start = time.perf_counter()
    trace, excitation, t_ex, keys = run_experiment(
        plan, progress=lambda t, d: say(f"   t = {t:6.0f} / {d:g} s ({time.perf_counter() - start:.0f} s wall)"))
    return _finish(args, plan, trace, excitation, t_ex, keys, out, fig, overlays, record, start)


def _finish(args, plan: Plan, trace, excitation, t_ex: float, keys: Mapping[str, str] | None, out: Path,
            fig: Path | None, overlays, record: Path | None, start: float) -> int:
    """Analyse a run, write its files (each whole or not at all), report."""
    k_eq = plan.settle
    data = data_from_trace(trace, excitation, t_ex, discard=plan.discard, periods=plan.periods,
                           equilibrium=(k_eq, k_eq + plan.equilibrium))
    measured = None
    if keys is None:
        print("aqm calibrate: note: the record has no router observations (an older record): the fits are "
              "relative to the told network (a version 1 file)", file=sys.stderr)
    else:
        measured = measure(trace, plan, keys)
    try:
        cal = analyse(data, plan, measured=measured)
    except ParameterError:
        raise
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise ParameterError(f"the measurement cannot be analysed: {exc}") from None
    files = [(_atomic_text(out, dumps(cal.to_dict(), indent=1) + "\n"), out)]
    if fig is not None:
        files.append((plot_calibration([cal, *overlays], fig), fig))
    if record is not None:
        files.append((write_record(record, trace, excitation, t_ex, plan, keys), record))
    _place(files)
    if args.json:
        print(dumps(cal.to_dict()))
    else:
        print(_summary(cal))
        print("\n== outputs")
        for label, (_, f) in zip(("calibration", "figure" if fig is not None else "record", "record"), files):
            print(f"   {label:<12} {f}")
    print(f"== {time.perf_counter() - start:.1f} s wall", file=sys.stderr)
    return 0


#: the columns of a record file
RECORD_COLUMNS = ("t", "q", "p", "r", "u", "clamped")


def write_record(path: Path, trace, excitation, t_ex: float, plan: Plan, keys: Mapping[str, str] | None) -> Path:
    """The experiment's samples, the router's observations and the plan as an .npz (to a temporary
    name, returned)."""
    import dataclasses

    from .calibrate_network import OBSERVATION_COLUMNS

    meta = {"excitation": excitation.to_dict(), "excitation_start": t_ex,
            "plan": {f.name: getattr(plan, f.name) for f in dataclasses.fields(plan)}, "keys": keys}
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.npz")
    cols = RECORD_COLUMNS + (OBSERVATION_COLUMNS if keys is not None else ())
    np.savez_compressed(tmp, meta=np.array(dumps(meta)), **{k: np.asarray(trace[k]) for k in cols})
    return tmp


def read_record(path: str | os.PathLike):
    """``(trace, excitation, excitation_start, plan, keys)`` of a record file (``keys`` None in a
    record without the router's observations); ParameterError if it is none."""
    from aqm_common.jsonutil import from_json
    from aqm_tuner.identify import Multisine

    from .trace import Trace

    from .calibrate_network import OBSERVATION_COLUMNS

    try:
        with np.load(path, allow_pickle=False) as z:
            meta = from_json(str(z["meta"]))
            keys = meta.get("keys")
            names = RECORD_COLUMNS + (OBSERVATION_COLUMNS if keys is not None else ())
            cols = {k: np.asarray(z[k], dtype=float) for k in names}
        plan_d = meta["plan"]
        plan = Plan(**{**plan_d, "network": tuple(plan_d["network"])})
        excitation = Multisine.from_dict(meta["excitation"])
        t_ex = float(meta["excitation_start"])
    except FileNotFoundError:
        raise ParameterError(f"--from-record {str(path)!r} does not exist") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ParameterError(f"--from-record {str(path)!r} is not a record of aqm calibrate: "
                             f"{type(exc).__name__}: {exc}") from None
    return Trace(cols), excitation, t_ex, plan, keys


def _atomic_text(path: Path, text: str) -> Path:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    return tmp
