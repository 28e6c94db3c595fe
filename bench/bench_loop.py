"""The ROS lockstep loop next to a bare rclpy ping-pong: steps per second, CPU per step, start-up.

    scripts/isolated .venv/bin/python bench/bench_loop.py [--rounds 5] [--duration 60]
        [--configs default,single,fast,rclpy-cdr,rclpy-executor] [--loops 1,2,5,10] [--json FILE]

The reference that holds still (issue 19): every round runs the ping-pong and each
configuration once, in an order that rotates from round to round, so that a change of
the machine's load hits all of them; each figure is the median over the rounds with
its spread (min-max), and every ratio is taken within a round, then its median.  Next
to the wall-clock rates, the load-independent figure: CPU seconds per loop step, all
processes of the run together, against CPU seconds per ping-pong round trip, both of
its processes together.

- ``pingpong`` (the reference): ``bench/pingpong.py`` in two processes, stock rclpy
  (its ``SingleThreadedExecutor``, message objects), for ``--pingpong-seconds``: round
  trips per wall second, and the CPU time of both processes over the counting window.
- a loop configuration: ``aqm run --duration D --no-plot --no-compare`` (the paper's
  example, lockstep, the MCAP recorder on) with the configuration's flags
  (:data:`CONFIGS`; ``rclpy-cdr`` and ``rclpy-executor`` are the default with rclpy's
  serialisation or rclpy's executors in place of aqm_common's hand-written ones, the
  side by side that justifies them).  The process tree is sampled every 0.2 s (utime + stime of
  ``aqm run`` and every process below it); from the recording, the receive times of
  the queue samples.  Steps per wall second and CPU per step are taken over the
  longest stretch between two samplings that lies inside the loop's running time;
  the start-up is the receive time of the first queue sample minus the moment the
  command was started.  Every run's recording is checked: duration / T queue samples
  and as many answers (``complete``).
- ``--loops K,...``: ``aqm run --loops K`` (K namespaced lockstep loops, each with all
  its topics recorded): aggregate steps per wall second of all loops and CPU per
  loop step, ``--loops-rounds`` rounds.

Targets (issue 19): the default at >= 0.5 x the ping-pong's rate or CPU per step <= 2 x
the ping-pong's CPU per round trip; the fastest configuration >= 1,500 steps/s with
every queue sample and answer recorded; start-up <= 3 s (default), <= 2 s (single
process).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from summary import record  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
TARGET_STEPS, TARGET_RATIO, TARGET_CPU_RATIO = 1500.0, 0.5, 2.0
TARGET_STARTUP = {"default": 3.0, "single": 2.0, "fast": 2.0}
DECIMATION = 10
#: name -> (what it is, the ``aqm run`` flags, environment variables of the run)
CONFIGS = {
    "default": ("three processes, full recording", [], {}),
    "single": ("--single-process, full recording", ["--single-process"], {}),
    "fast": (f"--single-process, telemetry and controller state every {DECIMATION}th sample",
             ["--single-process", "--set", f"aqm_plant.telemetry_decimation={DECIMATION}",
              "--set", f"aqm_pid_controller.state_decimation={DECIMATION}"], {}),
    # the side by side of the hand-written parts against rclpy's own (docs/performance.md)
    "rclpy-cdr": ("the default with rclpy's serialize_message/deserialize_message (AQM_CDR=rclpy)",
                  [], {"AQM_CDR": "rclpy"}),
    "rclpy-executor": ("the default with rclpy's executors (AQM_EXECUTOR=rclpy)", [],
                       {"AQM_EXECUTOR": "rclpy"}),
}


def _stop(proc: subprocess.Popen) -> None:
    """SIGINT, then SIGKILL after 5 s (the process is ours)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _cpu_seconds(pid: int) -> float | None:
    """utime + stime of ``pid`` [s] (its threads included); None once it is gone."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _tree(root: int) -> list[int]:
    """``root`` and every process below it."""
    parent = {}
    for d in Path("/proc").glob("[0-9]*"):
        try:
            parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += [c for c, pp in parent.items() if pp == p]
    return out


class CpuSampler(threading.Thread):
    """Samples (wall ns, {pid: CPU s}) of a process tree every ``period`` s until stopped.

    A process that ends between two samplings keeps its last value (its CPU since
    then is not counted: the windows used lie inside the loop's running time, when
    no process of the run ends)."""

    def __init__(self, root: int, period: float = 0.2) -> None:
        super().__init__(daemon=True)
        self.root, self.period = root, period
        self.samples: list[tuple[int, dict[int, float]]] = []
        self._stop_event = threading.Event()
        self._last: dict[int, float] = {}

    def run(self) -> None:
        while not self._stop_event.wait(self.period):
            now = time.time_ns()
            for pid in _tree(self.root):
                cpu = _cpu_seconds(pid)
                if cpu is not None:
                    self._last[pid] = cpu
            self.samples.append((now, dict(self._last)))

    def stop(self) -> None:
        self._stop_event.set()
        self.join(2)


def window(samples, first_ns: int, last_ns: int, times_ns: list[int]):
    """(steps, wall s, CPU s) over the longest stretch between two samplings inside
    [first_ns, last_ns]; None when there is none."""
    inside = [(t, c) for t, c in samples if first_ns <= t <= last_ns]
    if len(inside) < 2:
        return None
    (t0, c0), (t1, c1) = inside[0], inside[-1]
    cpu = sum(c1[p] - c0.get(p, 0.0) for p in c1)   # a process started inside counts whole
    steps = sum(1 for t in times_ns if t0 <= t <= t1)
    return steps, (t1 - t0) * 1e-9, cpu


def pingpong(seconds: float) -> dict:
    """Round trips per second of the bare ping-pong and CPU per round trip of both processes."""
    script = str(ROOT / "bench" / "pingpong.py")
    pong = subprocess.Popen([sys.executable, script, "pong"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        ping = subprocess.Popen([sys.executable, script, "ping", "--seconds", str(seconds)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        pong_cpu = []
        result = None
        for line in ping.stdout:
            if line.startswith("start"):
                pong_cpu.append(_cpu_seconds(pong.pid))
            elif line.startswith("{"):
                pong_cpu.append(_cpu_seconds(pong.pid))
                result = json.loads(line)
        ping.wait(60)
        if result is None or ping.returncode != 0:
            raise RuntimeError(f"pingpong failed: {ping.stderr.read().strip()}")
    finally:
        _stop(pong)
    n = result["round_trips"]
    cpu = result["cpu_seconds"] + (pong_cpu[-1] - pong_cpu[0])
    return {"rate": result["rate"], "cpu_ms_per_rt": 1e3 * cpu / n, "round_trips": n}


def _topic(ns: str, name: str) -> str:
    return f"{ns}/{name}" if ns else f"/{name}"


def loop_run(tmp: Path, duration: float, flags: list[str], namespaces: list[str],
             env: dict | None = None) -> dict:
    """One ``aqm run`` with ``flags``: steps/s and CPU per step over the running stretch,
    the start-up, and whether every loop (``namespaces``) was recorded completely."""
    from aqm_bringup.recorder import read_mcap

    out = Path(tempfile.mkdtemp(prefix="run.", dir=tmp))
    cmd = [str(BIN / "aqm"), "run", "--duration", str(duration), "--no-plot", "--no-compare",
           "--share-network", "--out", str(out), *flags]
    started = time.time_ns()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, **(env or {})})
    sampler = CpuSampler(proc.pid)
    sampler.start()
    try:
        output, _ = proc.communicate(timeout=600 + 20 * duration)
    finally:
        sampler.stop()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): "
                           f"{output[-3000:].decode(errors='replace')}")
    expected = int(round(duration / 0.01))
    samples: dict[str, list[int]] = {ns: [] for ns in namespaces}
    answers = {ns: 0 for ns in namespaces}
    mcaps = sorted(out.glob("**/run.mcap"))
    for mcap in mcaps:
        for topic, t, _m in read_mcap(mcap):
            for ns in namespaces:
                if topic == _topic(ns, "queue_length"):
                    samples[ns].append(t)
                elif topic == _topic(ns, "mark_probability"):
                    answers[ns] += 1
    times = sorted(t for ts in samples.values() for t in ts)
    if not times:
        raise RuntimeError(f"the recordings of {out} hold no queue sample")
    complete = all(len(samples[ns]) == expected and answers[ns] == expected for ns in namespaces)
    # inside the running stretch of every loop: from the last loop's first sample to the
    # first loop's last one
    first = max(min(ts) for ts in samples.values() if ts)
    last = min(max(ts) for ts in samples.values() if ts)
    w = window(sampler.samples, first, last, times)
    steps_per_s = cpu_ms = None
    if w is not None and w[0] > 0:
        steps_per_s, cpu_ms = w[0] / w[1], 1e3 * w[2] / w[0]
    # the CPU of the whole tree up to the first sample (the last sampling before it): the
    # start-up's load-independent part
    before = [c for t, c in sampler.samples if t <= min(times)]
    startup_cpu = sum(before[-1].values()) if before else None
    return {"steps": len(times), "steps_per_s": steps_per_s, "cpu_ms_per_step": cpu_ms,
            "startup_s": (min(times) - started) * 1e-9, "startup_cpu_s": startup_cpu,
            "complete": complete,
            "counts": {ns or "/": [len(samples[ns]), answers[ns]] for ns in namespaces},
            "expected": expected, "out": str(out)}


def med(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def _num(value, spec: str = ".2f") -> str:
    return "n/a" if value is None else format(value, spec)


def spread(values, spec: str = ".0f") -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "n/a"
    return f"{format(min(values), spec)}-{format(max(values), spec)}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds per loop run")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--pingpong-seconds", type=float, default=4.0)
    ap.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated: " + ", ".join(CONFIGS))
    ap.add_argument("--loops", default="1,2,5,10", help="K of the --loops runs ('' for none)")
    ap.add_argument("--loops-duration", type=float, default=20.0)
    ap.add_argument("--loops-rounds", type=int, default=3)
    ap.add_argument("--json", type=Path, help="write every round's figures to this file")
    args = ap.parse_args(argv)
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown:
        ap.error(f"unknown configuration(s) {', '.join(unknown)}: choose from {', '.join(CONFIGS)}")
    ks = [int(k) for k in args.loops.split(",") if k.strip()]
    tmp = Path(tempfile.mkdtemp(prefix="bench_loop."))
    print(f"machine: {os.cpu_count()} cores, load average "
          f"{'/'.join(f'{x:.1f}' for x in os.getloadavg())} at the start", flush=True)
    rounds: list[dict] = []
    items = ["pingpong", *configs]
    for r in range(args.rounds):
        order = items[r % len(items):] + items[:r % len(items)]
        got = {}
        for name in order:
            got[name] = (pingpong(args.pingpong_seconds) if name == "pingpong"
                         else loop_run(tmp, args.duration, CONFIGS[name][1], [""], CONFIGS[name][2]))
        rounds.append(got)
        pp = got["pingpong"]
        print(f"round {r + 1}: ping-pong {pp['rate']:.0f} round trips/s, {pp['cpu_ms_per_rt']:.3f} ms CPU "
              "per round trip; " + "; ".join(
                  f"{c} {got[c]['steps_per_s'] or 0:.0f} steps/s, {got[c]['cpu_ms_per_step'] or 0:.3f} ms "
                  f"CPU/step, start-up {got[c]['startup_s']:.2f} s"
                  + ("" if got[c]["complete"] else f", INCOMPLETE {got[c]['counts']}") for c in configs),
              flush=True)
    ping = [r["pingpong"]["rate"] for r in rounds]
    ping_cpu = [r["pingpong"]["cpu_ms_per_rt"] for r in rounds]
    n = len(rounds)
    print(f"\nROS lockstep loop ({args.duration:g} simulated s per run = {int(args.duration / 0.01)} steps), "
          f"{n} rounds interleaved with the ping-pong; median (min-max over the rounds)")
    print(f"  bare ping-pong: {med(ping):.0f} ({spread(ping)}) round trips/s, "
          f"{med(ping_cpu):.3f} ({spread(ping_cpu, '.3f')}) ms CPU per round trip, both processes")
    for c in configs:
        rate = [r[c]["steps_per_s"] for r in rounds]
        cpu = [r[c]["cpu_ms_per_step"] for r in rounds]
        ratio = [r[c]["steps_per_s"] / r["pingpong"]["rate"] for r in rounds if r[c]["steps_per_s"]]
        cratio = [r[c]["cpu_ms_per_step"] / r["pingpong"]["cpu_ms_per_rt"] for r in rounds
                  if r[c]["cpu_ms_per_step"]]
        start = [r[c]["startup_s"] for r in rounds]
        start_cpu = [r[c].get("startup_cpu_s") for r in rounds]
        # one process (single, fast) runs on one core at most: 1 / CPU per step is the rate it
        # gets from a free core, whatever the machine's load (the wall rate is its share of one)
        per_cpu = [1e3 / x for x in cpu if x]
        share = [r[c]["steps_per_s"] * r[c]["cpu_ms_per_step"] * 1e-3 for r in rounds
                 if r[c]["steps_per_s"] and r[c]["cpu_ms_per_step"]]
        complete = all(r[c]["complete"] for r in rounds)
        what = CONFIGS[c][0]
        print(f"  {c} ({what}): {med(rate):.0f} ({spread(rate)}) steps/s, ratio to the ping-pong "
              f"{med(ratio):.2f} ({spread(ratio, '.2f')}); {med(cpu):.3f} ({spread(cpu, '.3f')}) ms CPU "
              f"per step, {med(cratio):.2f} ({spread(cratio, '.2f')}) x the ping-pong's per round trip; "
              f"start-up {med(start):.2f} ({spread(start, '.2f')}) s; "
              + ("every queue sample and answer recorded" if complete else "RECORDING INCOMPLETE"))
        rounds_note = f"median of {n} rounds ({spread(rate)})"
        record(f"ROS loop, {c}: {what} (steps / wall s)", med(rate), "steps/s",
               TARGET_STEPS if c == "fast" else None, higher_is_better=True,
               reference="bare rclpy ping-pong, 2 processes (round trips/s)",
               reference_value=med(ping), reference_unit="round trips/s",
               note=rounds_note + ("; every queue sample and answer recorded" if complete
                                   else "; RECORDING INCOMPLETE"), bench="loop")
        record(f"ROS loop, {c}: steps/s over the ping-pong's round trips/s (per round)", med(ratio),
               "ratio", TARGET_RATIO if c == "default" else None, higher_is_better=True,
               note=f"median of {n} rounds ({spread(ratio, '.2f')})", bench="loop")
        record(f"ROS loop, {c}: CPU per step, all processes", med(cpu), "ms", None,
               reference="ping-pong: CPU per round trip, both processes", reference_value=med(ping_cpu),
               reference_unit="ms", note=f"median of {n} rounds ({spread(cpu, '.3f')} ms)", bench="loop")
        record(f"ROS loop, {c}: CPU per step over the ping-pong's CPU per round trip (per round)",
               med(cratio), "ratio", TARGET_CPU_RATIO if c == "default" else None,
               note=f"median of {n} rounds ({spread(cratio, '.2f')})", bench="loop")
        if "--single-process" in CONFIGS[c][1]:
            record(f"ROS loop, {c}: steps per CPU second (one process: the rate on a free core)",
                   med(per_cpu), "steps/s", None, higher_is_better=True,
                   note=f"1 / CPU per step, median of {n} rounds ({spread(per_cpu)}); the process had "
                        f"{_num(med(share))} ({spread(share, '.2f')}) of a core in the wall-rate window",
                   bench="loop")
        record(f"`aqm run`, {c}: command to first sample", med(start), "s", TARGET_STARTUP.get(c),
               bench="loop",
               note=f"median of {n} rounds ({spread(start, '.2f')} s); CPU of all its processes until "
                    f"then {_num(med(start_cpu))} ({spread(start_cpu, '.2f')}) s")
    loops = {}
    for k in ks:
        loops[k] = []
    for r in range(args.loops_rounds if ks else 0):
        for k in (ks if r % 2 == 0 else ks[::-1]):
            # (aqm run --loops 1 is the plain run: no namespace)
            namespaces = [f"/router{i + 1}" for i in range(k)] if k > 1 else [""]
            loops[k].append(loop_run(tmp, args.loops_duration, ["--loops", str(k)], namespaces))
    if ks:
        print(f"\n`aqm run --loops K` ({args.loops_duration:g} simulated s per loop, {args.loops_rounds} "
              "rounds, K in alternating order); median (min-max)")
    for k in ks:
        runs = loops[k]
        rate = [x["steps_per_s"] for x in runs]
        cpu = [x["cpu_ms_per_step"] for x in runs]
        start = [x["startup_s"] for x in runs]
        complete = all(x["complete"] for x in runs)
        windows = sum(1 for r in rate if r is not None)
        # a round has no figure when no two samplings of the process tree fell inside the
        # stretch where all K loops ran (a loop that ends before the last one starts)
        none = "" if windows == len(runs) else (
            f"; {len(runs) - windows} of {len(runs)} rounds without a stretch where all {k} loops ran")
        print(f"  K = {k:2d}: {_num(med(rate), '.0f')} ({spread(rate)}) loop steps/s in all, "
              f"{_num(med(cpu), '.3f')} ({spread(cpu, '.3f')}) ms CPU per loop step, start-up "
              f"{_num(med(start), '.2f')} s; "
              + ("every loop recorded completely" if complete else "RECORDING INCOMPLETE") + none)
        record(f"`aqm run --loops {k}`: loop steps / wall s, all loops", med(rate), "steps/s", None,
               higher_is_better=True,
               note=f"median of {windows} rounds ({spread(rate)}); {_num(med(cpu), '.3f')} ms CPU per "
                    f"loop step; " + ("every loop recorded completely" if complete else "RECORDING INCOMPLETE")
                    + none,
               bench="loop")
    if args.json:
        args.json.write_text(json.dumps({"rounds": rounds, "loops": loops}, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
