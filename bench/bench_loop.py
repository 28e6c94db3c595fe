"""The ROS lockstep loop's speed next to a bare rclpy ping-pong, and ``aqm run``'s start-up.

    scripts/isolated .venv/bin/python bench/bench_loop.py [--duration 20] [--rounds 2]
        [--json FILE]

Per round, interleaved so that a change of the machine's load hits both:

- ``pingpong``: ``bench/pingpong.py`` in two processes for ``--pingpong-seconds``: round
  trips per wall second (the middleware's ceiling for a two-process lockstep loop);
- ``loop``: ``aqm run --duration D --no-plot --no-compare`` (the paper's example,
  lockstep, the MCAP recorder running) as a process; from its recording, steps per
  wall second = (queue samples - 1) / (receive time of the last - of the first), and
  the start-up = receive time of the first queue sample - the moment the command was
  started (the process, its imports, the controller and tuner start, the first design
  pushed, the plant started, discovery, the plant released).

Prints the median over the rounds of each figure, the loop's ratio to the ping-pong,
and the targets of issue 11 (>= 1500 steps/s, >= 0.5 x ping-pong; start-up <= 2 s).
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
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from summary import record  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
TARGET_STEPS, TARGET_RATIO, TARGET_STARTUP = 1500.0, 0.5, 2.0


def _kill(proc: subprocess.Popen) -> None:
    """SIGINT, then SIGKILL after 5 s (the process is ours)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def pingpong(seconds: float, executor: str = "single") -> float:
    """Round trips per second of a bare ping-pong between two processes."""
    script = str(ROOT / "bench" / "pingpong.py")
    pong = subprocess.Popen([sys.executable, script, "pong", "--executor", executor],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = subprocess.run([sys.executable, script, "ping", "--seconds", str(seconds),
                              "--executor", executor], capture_output=True, text=True,
                             timeout=seconds + 60)
    finally:
        _kill(pong)
    if out.returncode != 0:
        raise RuntimeError(f"pingpong failed: {out.stderr.strip()}")
    return json.loads(out.stdout.strip().splitlines()[-1])["rate"]


NODES = ("aqm_plant", "aqm_pid_controller", "aqm_tuner")


def _children(pid: int) -> dict[str, int]:
    """The node processes ``aqm run`` (``pid``) started, by entry point name."""
    found = {}
    for d in Path("/proc").glob("[0-9]*"):
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if ppid != pid:
            continue
        for name in NODES:
            if any(c.endswith(b"/" + name.encode()) for c in cmd):
                found[name] = int(d.name)
    return found


def _cpu_seconds(pid: int) -> float:
    """utime + stime of ``pid`` [s] (its threads included)."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def loop_run(duration: float, tmp: Path, extra: list[str] = (), window: float = 5.0) -> dict:
    """One ``aqm run``: steps per wall second and the start-up, from its recording; CPU
    milliseconds per step of each process over a window of ``window`` wall s in mid-run."""
    from aqm_bringup.recorder import read_mcap

    out = Path(tempfile.mkdtemp(prefix="run.", dir=tmp))
    cmd = [str(BIN / "aqm"), "run", "--duration", str(duration), "--no-plot", "--no-compare",
           "--share-network", "--out", str(out), *extra]
    started = time.time_ns()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    cpu = {}
    try:
        deadline = time.monotonic() + 120
        pids = {}
        while len(pids) < len(NODES) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
            pids = _children(proc.pid)
        pids["aqm run (recorder)"] = proc.pid
        # past the start-up: the plant has been released (its log says so), the loop runs
        while proc.poll() is None and time.monotonic() < deadline and not any(
                "resumed at t = 0" in log.read_text(errors="replace")
                for log in (out / "logs").glob("aqm_plant*.log")):
            time.sleep(0.1)
        time.sleep(1.0)
        try:
            c0 = {k: _cpu_seconds(p) for k, p in pids.items()}
            w0 = time.time_ns()
            time.sleep(window)
            c1 = {k: _cpu_seconds(p) for k, p in pids.items()}
            w1 = time.time_ns()
        except OSError:                 # the run ended first: no window
            c0 = c1 = {}
            w0 = w1 = 0
        output, _ = proc.communicate(timeout=300 + 10 * duration)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    if proc.returncode != 0:
        raise RuntimeError(f"aqm run failed ({proc.returncode}): {output[-3000:].decode(errors='replace')}")
    times = [t for topic, t, _m in read_mcap(out / "run.mcap") if topic == "/queue_length"]
    if len(times) < 2:
        raise RuntimeError(f"the recording of {out} has {len(times)} queue samples")
    in_window = sum(1 for t in times if w0 <= t <= w1)
    if in_window:
        cpu = {k: 1e3 * (c1[k] - c0[k]) / in_window for k in c0}
    return {"steps": len(times), "steps_per_s": (len(times) - 1) / ((times[-1] - times[0]) * 1e-9),
            "startup_s": (times[0] - started) * 1e-9, "out": str(out), "cpu_ms_per_step": cpu}


def join(values, spec: str = ".0f") -> str:
    return " ".join(format(v, spec) for v in values)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=40.0, help="simulated seconds per loop run")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--pingpong-seconds", type=float, default=4.0)
    ap.add_argument("--set", action="append", default=[], help="passed to aqm run --set")
    ap.add_argument("--json", type=Path, help="write the figures to this file")
    args = ap.parse_args(argv)
    extra = [a for s in args.set for a in ("--set", s)]
    tmp = Path(tempfile.mkdtemp(prefix="bench_loop."))
    rates, loops = [], []
    for _ in range(args.rounds):
        rates.append(pingpong(args.pingpong_seconds))
        loops.append(loop_run(args.duration, tmp, extra))
    steps = statistics.median(r["steps_per_s"] for r in loops)
    startup = statistics.median(r["startup_s"] for r in loops)
    ping = statistics.median(rates)
    ratio = steps / ping
    print(f"ROS lockstep loop (aqm run, recorder on, {args.duration:g} simulated s = "
          f"{loops[0]['steps']} steps, {args.rounds} rounds interleaved with the ping-pong)")
    print(f"{'figure':<34} {'median':>9} {'rounds':>24}  target")
    print(f"{'loop steps / wall s':<34} {steps:9.0f} "
          f"{join(r['steps_per_s'] for r in loops):>24}  >= {TARGET_STEPS:.0f}"
          f" {'met' if steps >= TARGET_STEPS else 'NOT met'}")
    print(f"{'bare ping-pong round trips / s':<34} {ping:9.0f} "
          f"{join(rates):>24}  (reference)")
    print(f"{'loop / ping-pong':<34} {ratio:9.2f} {'':>24}  >= {TARGET_RATIO:g}"
          f" {'met' if ratio >= TARGET_RATIO else 'NOT met'}")
    print(f"{'aqm run: command to first sample':<34} {startup:8.2f}s "
          f"{join((r['startup_s'] for r in loops), '.2f'):>24}  <= {TARGET_STARTUP:g} s"
          f" {'met' if startup <= TARGET_STARTUP else 'NOT met'}")
    record("ROS lockstep loop with the recorder (steps / wall s)", steps, "steps/s", TARGET_STEPS,
           higher_is_better=True, reference="bare rclpy ping-pong, 2 processes (round trips/s)",
           reference_value=ping, reference_unit="round trips/s", note=f"median of {args.rounds} rounds", bench="loop")
    record("ROS loop / bare ping-pong", ratio, "ratio", TARGET_RATIO, higher_is_better=True,
           bench="loop")
    record("`aqm run`: command to first sample", startup, "s", TARGET_STARTUP, bench="loop",
           note="process start, imports, three nodes, first design pushed, discovery")
    cpu = [r["cpu_ms_per_step"] for r in loops if r["cpu_ms_per_step"]]
    if cpu:
        names = list(cpu[0])
        per = {k: statistics.median(c[k] for c in cpu) for k in names}
        print("CPU per loop step [ms] (median over the rounds, a 5 s window from 1 s after the plant's release): "
              + ", ".join(f"{k} {v:.3f}" for k, v in per.items())
              + f"; total {sum(per.values()):.3f}")
        record("ROS loop: CPU per step, all processes", sum(per.values()), "ms", None,
               note=", ".join(f"{k} {v:.2f}" for k, v in per.items()), bench="loop")
    if args.json:
        args.json.write_text(json.dumps({"steps_per_s": steps, "pingpong_per_s": ping,
                                         "ratio": ratio, "startup_s": startup,
                                         "rounds": {"loop": loops, "pingpong": rates}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
