"""A node killed on a live loop: how long the other nodes' sends stall, and the misses it costs.

Runs the paper's example as a lockstep loop (``config/paper_example.yaml``) and, every
``--every`` simulated seconds, stops the tuner's process
with ``--signals`` (``kill``: SIGKILL, as a crash; ``term``: SIGTERM, a clean exit), starts
it again ``--down`` wall seconds later, lets it run (its first log line, then ``--up``
wall seconds: a stop must find the node running, not still importing), and reads the
recording back:

- ``stalls``: stretches of more than ``--stall`` wall seconds [s] between two consecutive
  plant samples as the recorder received them (the loop stood still), each with its length;
- ``misses``: the plant's ``lockstep_misses`` (a wait of ``lockstep_timeout`` = 1 s for an
  answer that did not come).

``--transports default,udp``: ``default`` is what every run of the project uses
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: rmw_fastrtps gives each participant Fast DDS's
shared-memory transport next to UDPv4); ``udp`` runs the node processes on UDPv4 only
(``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``, ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``, the peer
127.0.0.1), which is only allowed inside the private network namespace ``scripts/isolated``
makes (SUBNET discovery there cannot leave the machine).  The configurations are
interleaved over ``--rounds``.  Why a SIGKILL stalls the others with shared memory:
docs/stack.md, "A killed node and the others' sends".

Run:  scripts/isolated .venv/bin/python bench/bench_kill.py [--kills 29] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from aqm_common.rosenv import choose_domain_id, in_private_netns, ros_environment
from aqm_plant.node import ACK_WAIT
from aqm_plant.params import TIME_MAX

#: the node stopped: the tuner (the controller or the plant down would miss answers anyway)
NODE = "aqm_tuner"
SIGNALS = {"kill": signal.SIGKILL, "term": signal.SIGTERM}
TRANSPORTS = ("default", "udp")
#: the node processes on UDPv4 only (inside the private namespace: see the docstring)
UDP_ONLY = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
            "ROS_STATIC_PEERS": "127.0.0.1"}


def one_run(tmp: Path, domain_id: int, sig: str, transport: str, kills: int,
            every: float, down: float, up: float, stall: float) -> dict:
    """One lockstep run with ``kills`` stops and restarts of the tuner: its stalls and misses."""
    from aqm_bringup.orchestrate import Event, StackRun
    from aqm_bringup.stack_config import find_config

    out = Path(tempfile.mkdtemp(prefix=f"{transport}-{sig}.", dir=tmp))
    env = ros_environment(domain_id, str(out / "roslog"))
    if transport == "udp":
        env.update(UDP_ONLY)
    duration = every * (kills + 1)
    stops: list[float] = []

    def action(run) -> str:
        proc = run.procs[NODE].proc
        stops.append(time.time())
        os.killpg(proc.pid, SIGNALS[sig])
        proc.wait(10)
        time.sleep(down)
        run.start_process(NODE)
        # the next stop must find the node running, not in its start-up: wait for its
        # first log line (written once its node exists), then ``up`` s more
        log, deadline = run.procs[NODE].log_path, time.monotonic() + 30.0
        while time.monotonic() < deadline and not log.read_text(errors="replace").strip():
            time.sleep(0.05)
        time.sleep(up)
        return "restarted"

    events = [Event(every * (k + 1), f"{sig} {NODE} {k + 1}", action) for k in range(kills)]
    over = {"aqm_plant": {"duration": duration, "lockstep_timeout": 1.0}}
    # a SIGKILLed tuner's telemetry reader stays matched until its participant's lease ends
    # (Fast DDS: 20 s), and the plant at its end waits up to ACK_WAIT (30 s) for every reader's
    # acknowledgements: the run's own stall timeout (30 s) must outlast that
    run = StackRun(find_config("paper_example.yaml"), out, env, overrides=over, duration=duration,
                   events=events, log=lambda line: None, stall_timeout=ACK_WAIT + 30.0)
    outcome = run.run()
    wall, misses = recorded_samples(outcome.mcap)
    gaps = np.diff(wall)
    long = np.flatnonzero(gaps > stall)
    return {"transport": transport, "signal": sig, "kills": len(stops),
            "samples": int(wall.size), "misses": int(misses[-1]) if misses.size else 0,
            "stalls": [round(float(gaps[k]), 3) for k in long]}


def recorded_samples(mcap: Path) -> tuple[np.ndarray, np.ndarray]:
    """The wall times [s] at which the recorder received each plant sample (telemetry), and
    the plant's ``lockstep_misses`` in each."""
    from aqm_bringup.recorder import read_mcap
    from aqm_common.interfaces import diagnostic_values

    wall, misses = [], []
    for _, log_time_ns, msg in read_mcap(mcap, ["/aqm_plant/telemetry"]):
        wall.append(log_time_ns / 1e9)
        misses.append(diagnostic_values(msg)["lockstep_misses"])
    return np.array(wall), np.array(misses)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--signals", default="kill,term",
                    help="comma-separated: " + ", ".join(SIGNALS))
    ap.add_argument("--transports", default="default,udp",
                    help="comma-separated: " + ", ".join(TRANSPORTS))
    ap.add_argument("--kills", type=int, default=29, help="stops and restarts per run (>= 1)")
    ap.add_argument("--every", type=float, default=40.0,
                    help="simulated seconds between stops (> 0)")
    ap.add_argument("--down", type=float, default=0.5,
                    help="wall seconds a stopped node stays down (>= 0)")
    ap.add_argument("--up", type=float, default=1.0,
                    help="wall seconds a restarted node runs (after its first log line) before "
                         "the next stop can come (>= 0)")
    ap.add_argument("--stall", type=float, default=0.2,
                    help="a gap between samples counted as a stall [wall s]")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", type=Path, help="write every run's figures to this file")
    ap.add_argument("--keep", action="store_true", help="keep the runs' recordings and logs")
    args = ap.parse_args(argv)
    signals = [s.strip() for s in args.signals.split(",") if s.strip()]
    transports = [t.strip() for t in args.transports.split(",") if t.strip()]
    bad = [s for s in signals if s not in SIGNALS] + [t for t in transports if t not in TRANSPORTS]
    if bad:
        ap.error(f"unknown signal or transport {', '.join(bad)}: signals {', '.join(SIGNALS)}, "
                 f"transports {', '.join(TRANSPORTS)}")
    if not signals or not transports:
        ap.error(f"--signals {args.signals!r}, --transports {args.transports!r}: at least one "
                 "of each")
    wrong = [f"--{name} {value!r} (must be {want})" for name, value, ok, want in (
        ("kills", args.kills, args.kills >= 1, ">= 1"),
        ("rounds", args.rounds, args.rounds >= 1, ">= 1"),
        ("every", args.every, 0 < args.every <= TIME_MAX / (max(args.kills, 1) + 1),
         f"in (0, {TIME_MAX:g} / (kills + 1)]: the run lasts every x (kills + 1) simulated s"),
        ("down", args.down, 0 <= args.down <= 60, "in [0, 60] wall s"),
        ("up", args.up, 0 <= args.up <= 60, "in [0, 60] wall s"),
        ("stall", args.stall, 0 < args.stall <= 60, "in (0, 60] wall s")) if not ok]
    if wrong:
        ap.error("; ".join(wrong))       # NaN fails every comparison, so it lands here too
    if args.json is not None and not args.json.parent.is_dir():
        ap.error(f"--json {str(args.json)!r}: the directory {str(args.json.parent)!r} does "
                 "not exist")
    if "udp" in transports and not in_private_netns():
        ap.error("--transports udp runs discovery with ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET: only "
                 "inside the private network namespace (run this through scripts/isolated)")
    tmp = Path(tempfile.mkdtemp(prefix="bench_kill."))
    domain_id = choose_domain_id()
    # this process's own participant (the recorder) too: LOCALHOST, the domain, a log dir here
    os.environ.update(ros_environment(domain_id, str(tmp / "roslog")))
    configs = [(t, s) for t in transports for s in signals]
    print(f"machine: {os.cpu_count()} cores, load average "
          f"{'/'.join(f'{x:.1f}' for x in os.getloadavg())} at the start; {args.kills} stops of "
          f"{NODE} per run, every {args.every:g} simulated s, down {args.down:g} s, then up "
          f"{args.up:g} s at least", flush=True)
    runs = []
    for r in range(args.rounds):
        for transport, sig in configs[r % len(configs):] + configs[:r % len(configs)]:
            got = one_run(tmp, domain_id, sig, transport, args.kills, args.every,
                          args.down, args.up, args.stall)
            runs.append(got)
            print(f"round {r + 1}: {transport}, SIG{sig.upper()}: {got['kills']} stops, "
                  f"{len(got['stalls'])} stalls > {args.stall:g} s {got['stalls']}, "
                  f"{got['misses']} lockstep misses ({got['samples']} samples)", flush=True)
    print("\nin all (every round):")
    for transport, sig in configs:
        mine = [g for g in runs if g["transport"] == transport and g["signal"] == sig]
        stalls = [s for g in mine for s in g["stalls"]]
        print(f"  {transport:7s} SIG{sig.upper():4s}: {sum(g['kills'] for g in mine)} stops, "
              f"{len(stalls)} stalls > {args.stall:g} s (longest {max(stalls, default=0):.2f} s, "
              f"{sum(stalls):.1f} s in all), {sum(g['misses'] for g in mine)} lockstep misses")
    if args.json:
        args.json.write_text(json.dumps(runs, indent=1))
    if args.keep:
        print(f"recordings and logs: {tmp}")
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
