"""Network hygiene for every process that starts ROS nodes (pure Python).

Every ROS process that a test, a benchmark, CI or ``aqm run`` starts gets
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, its own ``ROS_DOMAIN_ID`` and a
``ROS_LOG_DIR`` in a temporary directory; where possible (root, ``unshare``
and ``ip`` present) the whole run also moves into a private network namespace
whose only interface is loopback, so DDS discovery cannot leave the machine.
"""

from __future__ import annotations

import functools
import itertools
import os
import random
import shutil
import subprocess
import sys
import tempfile
from typing import Mapping, Sequence

#: set in the environment once a process runs inside the private namespace
NETNS_MARK = "AQM_PRIVATE_NETNS"
#: Fast DDS (2.14) reads its default participant profile from this variable's file
FASTDDS_PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
#: the participant profile of ``aqm run``'s own process (its recorder's and its client's
#: participant, which starts before the node processes): initial announcements that last
#: through their start-up, so that they learn of it at once instead of at its next 3 s lease
#: announcement.  Set for that process only (:class:`aqm_bringup.orchestrate.Session`): in
#: every process of ``aqm run --loops 10`` (31 participants) the announcements kept a
#: plant's parameter service from being found within 15 s
DISCOVERY_PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fastdds_discovery.xml")

#: the ROS_DOMAIN_IDs the project picks from when none is given: 5..94 (0, the default
#: every ROS install uses, and the low ids people pick by hand are avoided; 101 is the
#: highest id Fast DDS's port formula allows on Linux)
DOMAIN_IDS = range(5, 95)
#: the environment variable that fixes the domain id for scripts/isolated, ``aqm run``
#: and the tests (e.g. ``AQM_DOMAIN_ID=42 make test``)
DOMAIN_ENV = "AQM_DOMAIN_ID"


def check_domain_id(domain_id) -> int:
    """``domain_id`` as an int in [0, 101]; ValueError naming the value and the range."""
    try:
        value = int(str(domain_id).strip())
    except ValueError:
        raise ValueError(f"ROS_DOMAIN_ID = {domain_id!r} is not an integer: must be in [0, 101]") from None
    if not 0 <= value <= 101:
        raise ValueError(f"ROS_DOMAIN_ID = {domain_id!r} is out of range: must be in [0, 101]")
    return value


def choose_domain_id(requested=None, environ: Mapping[str, str] | None = None) -> int:
    """The one domain-id rule (``aqm run``, ``scripts/isolated``, the tests): ``requested``
    (a ``--domain-id`` flag) if given, else ``$AQM_DOMAIN_ID``, else a random id of
    :data:`DOMAIN_IDS`.  Raises ValueError for an id outside [0, 101]."""
    env = os.environ if environ is None else environ
    if requested is None:
        requested = env.get(DOMAIN_ENV) or None
    if requested is None:
        return random.choice(DOMAIN_IDS)
    return check_domain_id(requested)


def domain_ids(first: int) -> "itertools.cycle[int]":
    """Distinct domain ids for the tests of one run: :data:`DOMAIN_IDS` in order from
    the one after ``first`` (the run's own id, :func:`choose_domain_id`), cycling."""
    ids = list(DOMAIN_IDS)
    start = (ids.index(first) + 1) if first in ids else 0
    return itertools.cycle(ids[start:] + ids[:start])


def ros_environment(domain_id: int, log_dir: str, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: ``os.environ``) with the three hygiene variables set."""
    domain_id = check_domain_id(domain_id)
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_LOG_DIR"] = str(log_dir)
    env.pop("ROS_STATIC_PEERS", None)
    env.setdefault("PYTHONUNBUFFERED", "1")
    # a node that dies of a signal (a segfault in the middleware at shutdown was seen once)
    # leaves the Python stacks of its threads in its log
    env.setdefault("PYTHONFAULTHANDLER", "1")
    if env.get(FASTDDS_PROFILES_ENV) == DISCOVERY_PROFILE:
        del env[FASTDDS_PROFILES_ENV]       # aqm run's own process's (see DISCOVERY_PROFILE)
    return env


def in_private_netns() -> bool:
    """True when this process runs in a namespace made by :func:`netns_command`."""
    return os.environ.get(NETNS_MARK) == "1"


@functools.lru_cache(maxsize=1)
def can_make_netns() -> bool:
    """Whether a private network namespace can be made here: root, ``unshare`` and ``ip``
    on PATH, and ``unshare --net`` actually allowed (a container may refuse it)."""
    if not (hasattr(os, "geteuid") and os.geteuid() == 0
            and shutil.which("unshare") and shutil.which("ip")):
        return False
    probe = subprocess.run(["unshare", "--net", "true"], capture_output=True)
    return probe.returncode == 0


def netns_command(argv: Sequence[str]) -> list[str]:
    """``argv`` wrapped to run in a new loopback-only network namespace."""
    script = f'ip link set lo up && export {NETNS_MARK}=1 && exec "$@"'
    return ["unshare", "--net", "--", "sh", "-c", script, "aqm-netns", *argv]


def reexec_in_private_netns(argv: Sequence[str]) -> None:
    """Replace this process by ``argv`` run inside a private network namespace, if possible.

    ``argv`` is the command that restarts the caller, e.g.
    ``[sys.executable, "-m", "aqm_bringup.cli", *sys.argv[1:]]``.  Returns (doing
    nothing) when already isolated or when isolation is not possible here; the
    caller then still relies on ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``.
    """
    if in_private_netns() or not can_make_netns():
        return
    cmd = netns_command(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvp(cmd[0], cmd)


def ros_value(v) -> str:
    """A Python value as a ``-p name:=value`` command-line literal."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(ros_value(x) for x in v) + "]"
    return str(v)


def ros_args(params=None, params_files: Sequence[str] = (), remaps=None, name: str | None = None,
             log_level: str | None = None) -> list[str]:
    """``--ros-args`` for a node: parameter files, ``-p`` values, remaps, node name, log level."""
    args = ["--ros-args"]
    for f in params_files:
        args += ["--params-file", str(f)]
    for k, v in (params or {}).items():
        args += ["-p", f"{k}:={ros_value(v)}"]
    if name:
        args += ["-r", f"__node:={name}"]
    for a, b in (remaps or {}).items():
        args += ["-r", f"{a}:={b}"]
    if log_level:
        args += ["--log-level", log_level]
    return args


USAGE = "usage: scripts/isolated [--domain-id N] COMMAND [ARGS...]"


def main(argv: Sequence[str] | None = None) -> int:
    """Run a command with the hygiene above (``scripts/isolated``, ``make test``, ``make run``).

    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, ``ROS_DOMAIN_ID`` (:func:`choose_domain_id`:
    ``--domain-id``, else ``AQM_DOMAIN_ID``, else random in 5..94), ``ROS_LOG_DIR`` (kept if set, else
    a new temporary directory), and a private loopback-only network namespace when
    :func:`can_make_netns`; otherwise a warning, and loopback-only discovery alone.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    domain = None
    if args[:1] == ["--domain-id"]:
        if len(args) < 2:
            print(USAGE, file=sys.stderr)
            return 2
        domain, args = args[1], args[2:]
    if not args:
        print(USAGE, file=sys.stderr)
        return 2
    try:
        domain = choose_domain_id(domain)
        log_dir = os.environ.get("ROS_LOG_DIR") or tempfile.mkdtemp(prefix="aqm-roslog.")
        env = ros_environment(domain, log_dir)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cmd = list(args)
    if not in_private_netns():
        if can_make_netns():
            cmd = netns_command(args)
        else:
            print("isolated: no private network namespace here (needs root and unshare); "
                  "relying on ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execvpe(cmd[0], cmd, env)
    except OSError as exc:
        print(f"error: cannot run {cmd[0]!r}: {exc.strerror}", file=sys.stderr)
        return 127


if __name__ == "__main__":
    sys.exit(main())
