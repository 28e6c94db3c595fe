"""The Linux plant's network: its namespaces, links, routes and processes (no ROS, no numpy).

:class:`Network` builds, from the calling process (which stays in its own namespace):

    senders ns                router ns                              receivers ns
    snd0 192.0.2.2  <-veth->  rs0 192.0.2.1   [TUN aqmtun]   rr0 198.51.100.1  <-veth->  rcv0 198.51.100.2

Three processes, each in a network namespace of its own made with ``unshare`` (anonymous:
held only by the process, never named under /run/netns), each dying with the process that
built them (``PR_SET_PDEATHSIG``): the data plane (``linux_dataplane.c``, in the router's
namespace, owning the TUN device), the senders and the receivers (:mod:`aqm_plant.linux_flows`).
So when the parent exits, crashes or is killed with SIGKILL, the processes die, the
namespaces with them, and the veth pairs with their namespaces: nothing is left.

In the router's namespace, policy routing sends what arrives from the senders' link into the
TUN device (``ip rule add iif rs0 lookup 100``; table 100: ``default dev aqmtun``); what the
data plane writes back into the TUN device arrives on ``aqmtun`` and takes the main table to
the receivers.  The receivers' ACKs take the main table straight back to the senders: they
bypass the queue.  Every link has the MTU of the plant (1000 bytes by default).

The helper is compiled with the system C compiler (``cc``, ``gcc``) on first use, once per
version of its source, into a cache directory (:func:`helper_path`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["HELPER_SOURCE", "missing", "helper_path", "build_helper", "Network", "Sample", "SAMPLE",
           "SUBNETS", "TUN_NAME", "NetworkError"]

HELPER_SOURCE = Path(__file__).with_name("linux_dataplane.c")
TUN_NAME = "aqmtun"
#: (senders' link, receivers' link): TEST-NET-1 and TEST-NET-2 (RFC 5737), inside private namespaces
SUBNETS = ("192.0.2", "198.51.100")
PORT = 5001
#: the ``struct sample`` of linux_dataplane.c
_SAMPLE_FIELDS = ("type marking index tick_late_ns q p C Tp arrivals ect_arrivals marks early_drops "
                  "overflow_drops departures departed_bytes lost_slots busy_ns sojourn_ns q_integral "
                  "late_sum_ns late_max_ns released write_errors reads").split()
SAMPLE = struct.Struct("=iiqqqddd16q")
_READY = struct.Struct("=iiii")
_CMD = struct.Struct("=iidq")
CMD_SET_P, CMD_SET_RATE, CMD_SET_TP, CMD_START = 1, 2, 3, 4
MSG_READY, MSG_SAMPLE = 100, 101


class NetworkError(RuntimeError):
    """The network could not be built, or a part of it died (the message says which)."""


@dataclass(frozen=True)
class Sample:
    """One sample of the data plane (the fields of ``struct sample``; times in ns)."""

    type: int
    marking: int
    index: int
    tick_late_ns: int
    q: int
    p: float
    C: float
    Tp: float
    arrivals: int
    ect_arrivals: int
    marks: int
    early_drops: int
    overflow_drops: int
    departures: int
    departed_bytes: int
    lost_slots: int
    busy_ns: int
    sojourn_ns: int
    q_integral: int
    late_sum_ns: int
    late_max_ns: int
    released: int
    write_errors: int
    reads: int

    @classmethod
    def unpack(cls, raw: bytes) -> "Sample":
        return cls(*SAMPLE.unpack(raw))


assert len(_SAMPLE_FIELDS) == len(Sample.__dataclass_fields__)


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def missing() -> str | None:
    """Why the Linux plant cannot run here (one line naming what is missing), or None."""
    if not sys.platform.startswith("linux"):
        return f"model = linux needs Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return ("model = linux needs root (it creates network namespaces, veth links and a TUN "
                f"device); this process runs as uid {os.geteuid()}")
    if not os.path.exists("/dev/net/tun"):
        return "model = linux needs /dev/net/tun (the tun kernel module), which is missing"
    for tool in ("ip", "nsenter"):
        if shutil.which(tool) is None:
            return f"model = linux needs `{tool}` on PATH (iproute2 / util-linux), which is missing"
    if _compiler() is None and not helper_path().exists():
        return ("model = linux needs a C compiler (cc or gcc) to build its data-plane helper: "
                "`apt-get install gcc`")
    return None


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "aqm_plant"


def helper_path() -> Path:
    """Where the helper of this version of its source is (or will be) compiled."""
    digest = hashlib.sha256(HELPER_SOURCE.read_bytes()).hexdigest()[:16]
    return _cache_dir() / f"linux_dataplane-{digest}"


def build_helper() -> Path:
    """The compiled helper, compiled now if this version is not yet (atomic: parallel builds are safe)."""
    path = helper_path()
    if path.exists():
        return path
    cc = _compiler()
    if cc is None:
        raise NetworkError(missing() or "no C compiler")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    proc = subprocess.run([cc, "-O2", "-Wall", "-o", str(tmp), str(HELPER_SOURCE)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise NetworkError(f"compiling {HELPER_SOURCE.name} with {cc} failed:\n{proc.stderr.strip()}")
    os.replace(tmp, path)
    return path


def _run(cmd: list[str], stdin: str | None = None) -> None:
    proc = subprocess.run(cmd, input=stdin, capture_output=True, text=True)
    if proc.returncode != 0:
        what = " ".join(cmd) + (f" <<< {stdin!r}" if stdin else "")
        raise NetworkError(f"`{what}` failed: {proc.stderr.strip() or proc.stdout.strip()}")


class Network:
    """The namespaces, links and processes of one Linux plant (see the module docstring).

    Parameters: ``buffer`` [packets], ``mtu`` [bytes], ``C`` [packets/s], ``Tp`` [s],
    ``seed`` (the data plane's draws), ``drop_above``, ``ecn`` (the hosts negotiate ECN),
    ``cc`` (the senders' congestion control), ``initial_window`` [packets] (the senders'
    route's ``initcwnd``), ``sample_period`` [s], ``rt_priority`` (SCHED_FIFO priority of
    the data plane, 0: none), ``cpu`` (pin the data plane, -1: no pin).
    """

    def __init__(self, *, buffer: int, mtu: int, C: float, Tp: float, seed: int, drop_above: float,
                 ecn: bool, cc: str, initial_window: int, sample_period: float, rt_priority: int,
                 cpu: int, startup_timeout: float = 20.0) -> None:
        self.procs: dict[str, subprocess.Popen] = {}
        self.socks: dict[str, socket.socket] = {}
        self.sample_period = float(sample_period)
        self._status: dict[str, dict] = {"senders": {}, "receivers": {}}
        helper = str(build_helper())
        me = str(os.getpid())
        try:
            dp_parent, dp_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            dp_parent.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            self.socks["dataplane"] = dp_parent
            self.procs["dataplane"] = subprocess.Popen(
                [helper, "dataplane", me, str(dp_child.fileno()), TUN_NAME, str(int(buffer)), str(int(mtu)),
                 repr(float(C)), repr(float(Tp)), str(int(seed)), repr(float(drop_above)),
                 str(int(rt_priority)), str(int(cpu))],
                pass_fds=[dp_child.fileno()], stdin=subprocess.DEVNULL, stderr=subprocess.PIPE)
            dp_child.close()
            ready = self._recv("dataplane", startup_timeout)
            typ, self.realtime, self.pinned_cpu, _ = _READY.unpack(ready)
            if typ != MSG_READY:
                raise NetworkError(f"the data plane answered {typ} instead of ready")
            opts = {"address": f"{SUBNETS[1]}.2", "port": PORT, "ecn": bool(ecn), "cc": cc,
                    "period": self.sample_period}
            for role in ("receivers", "senders"):
                parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                self.socks[role] = parent
                self.procs[role] = subprocess.Popen(
                    [helper, "netns-exec", me, "--", sys.executable, "-m", "aqm_plant.linux_flows", role,
                     str(child.fileno()), json.dumps(opts)],
                    pass_fds=[child.fileno()], stdin=subprocess.DEVNULL, stderr=subprocess.PIPE)
                child.close()
            for role in ("receivers", "senders"):     # in their namespaces now
                self._await("hello", role, startup_timeout)
            self._configure(mtu, initial_window)
            self.tell("receivers", {"cmd": "listen"})   # its address exists now
            self._await("ready", "receivers", startup_timeout)
        except BaseException:
            self.close()
            raise

    # -- set-up ----------------------------------------------------------------------
    def _recv(self, role: str, timeout: float) -> bytes:
        sock = self.socks[role]
        sock.settimeout(timeout)
        try:
            raw = sock.recv(1 << 16)
        except socket.timeout:
            raise NetworkError(f"the {role} process did not answer within {timeout:g} s"
                               f"{self._exit_text(role)}") from None
        finally:
            sock.settimeout(None)
        if not raw:
            raise NetworkError(f"the {role} process ended{self._exit_text(role)}")
        return raw

    def _exit_text(self, role: str) -> str:
        proc = self.procs.get(role)
        if proc is None or proc.poll() is None:
            return ""
        err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
        return f" (exit status {proc.returncode}{': ' + err.splitlines()[-1] if err else ''})"

    def _await(self, word: str, role: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:
            doc = json.loads(self._recv(role, max(0.1, deadline - time.monotonic())))
            if doc.get(word) == role:
                return
            if time.monotonic() > deadline:
                raise NetworkError(f"the {role} process did not say {word} within {timeout:g} s")

    def _configure(self, mtu: int, initial_window: int) -> None:
        """The veth pairs (made straight into the namespaces: no name ever exists here), addresses,
        routes, the policy rule into the TUN device, and the router's sysctls."""
        pid = {role: str(p.pid) for role, p in self.procs.items()}
        s, r = SUBNETS
        _run(["ip", "link", "add", "snd0", "netns", pid["senders"], "mtu", str(mtu), "type", "veth",
              "peer", "name", "rs0", "netns", pid["dataplane"], "mtu", str(mtu)])
        _run(["ip", "link", "add", "rcv0", "netns", pid["receivers"], "mtu", str(mtu), "type", "veth",
              "peer", "name", "rr0", "netns", pid["dataplane"], "mtu", str(mtu)])
        batches = {
            "dataplane": [
                "link set lo up", f"addr add {s}.1/24 dev rs0", "link set rs0 up",
                f"addr add {r}.1/24 dev rr0", "link set rr0 up",
                f"link set {TUN_NAME} mtu {mtu} up",
                "rule add iif rs0 lookup 100 pref 100", f"route add default dev {TUN_NAME} table 100"],
            "senders": [
                "link set lo up", f"addr add {s}.2/24 dev snd0", "link set snd0 up",
                f"route add default via {s}.1 dev snd0 initcwnd {int(initial_window)}"],
            "receivers": [
                "link set lo up", f"addr add {r}.2/24 dev rcv0", "link set rcv0 up",
                f"route add default via {r}.1 dev rcv0"],
        }
        sysctl = " ".join(f"echo {v} > /proc/sys/net/{k};" for k, v in (
            ("ipv4/ip_forward", 1), ("ipv4/conf/all/rp_filter", 0), ("ipv4/conf/default/rp_filter", 0),
            ("ipv4/conf/all/send_redirects", 0), ("ipv6/conf/all/disable_ipv6", 1)))
        _run(["nsenter", "-t", pid["dataplane"], "-n", "sh", "-c", sysctl])
        for role, cmds in batches.items():
            _run(["nsenter", "-t", pid[role], "-n", "ip", "-batch", "-"], stdin="\n".join(cmds) + "\n")
        per_if = " ".join(f"echo 0 > /proc/sys/net/ipv4/conf/{i}/rp_filter;" for i in ("rs0", "rr0", TUN_NAME))
        _run(["nsenter", "-t", pid["dataplane"], "-n", "sh", "-c", per_if])

    # -- the run ---------------------------------------------------------------------
    def command(self, typ: int, value: float = 0.0, code: int = 0, t_ns: int = 0) -> None:
        """A command to the data plane (never blocks for long: the data plane reads at once)."""
        self.socks["dataplane"].send(_CMD.pack(typ, code, float(value), int(t_ns)))

    def start(self, t0_ns: int, offsets: list[float]) -> None:
        """Sample 0 at ``t0_ns`` (CLOCK_MONOTONIC); the flows start at ``t0 + offsets[i]``."""
        self.command(CMD_START, self.sample_period, t_ns=t0_ns)
        self.tell("senders", {"cmd": "start", "t0_ns": int(t0_ns), "offsets": [float(x) for x in offsets]})

    def tell(self, role: str, doc: dict[str, Any]) -> None:
        self.socks[role].send(json.dumps(doc).encode())

    def next_sample(self, timeout: float) -> Sample:
        """The data plane's next sample (waits at most ``timeout`` s)."""
        self.poll_status()
        raw = self._recv("dataplane", timeout)
        return Sample.unpack(raw)

    def poll_status(self) -> None:
        """Take the newest reports of the senders and the receivers (never blocks)."""
        for role in ("senders", "receivers"):
            sock = self.socks.get(role)
            while sock is not None:
                try:
                    raw = sock.recv(1 << 20, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                if not raw:
                    raise NetworkError(f"the {role} process ended{self._exit_text(role)}")
                self._status[role] = json.loads(raw)

    def flow_table(self, role: str, timeout: float = 5.0) -> list[dict]:
        """Every flow's ports and TCP_INFO as the ``role`` (senders or receivers) sees it now."""
        self.tell(role, {"cmd": "table"})
        deadline = time.monotonic() + timeout
        while True:
            doc = json.loads(self._recv(role, max(0.1, deadline - time.monotonic())))
            if "table" in doc:
                return doc["table"]
            self._status[role] = doc
            if time.monotonic() > deadline:
                raise NetworkError(f"the {role} process did not send its flow table within {timeout:g} s")

    def status(self, role: str) -> dict:
        return self._status[role]

    def pids(self) -> dict[str, int]:
        return {role: p.pid for role, p in self.procs.items()}

    def close(self) -> None:
        """Kill the processes (their namespaces, links and device go with them) and wait for them."""
        for sock in self.socks.values():
            sock.close()
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
            if proc.stderr:
                proc.stderr.close()
        self.procs.clear()
        self.socks.clear()


def _selftest() -> None:   # pragma: no cover - a manual check: python -m aqm_plant.linux_net
    net = Network(buffer=800, mtu=1000, C=250.0, Tp=0.3, seed=1, drop_above=1.0, ecn=True, cc="reno",
                  initial_window=1, sample_period=0.01, rt_priority=50, cpu=-1)
    print("built", net.pids(), "rt", net.realtime, "cpu", net.pinned_cpu)
    net.start(time.monotonic_ns(), [0.0] * 4)
    net.command(CMD_SET_P, 0.05)
    for _ in range(500):
        s = net.next_sample(2.0)
    print(s, net.status("senders"), net.status("receivers"))
    net.close()


if __name__ == "__main__":   # pragma: no cover
    _selftest()
