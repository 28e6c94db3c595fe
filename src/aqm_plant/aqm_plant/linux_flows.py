"""The Linux plant's end hosts: N kernel TCP senders, and their receivers (no ROS, no numpy).

Each role runs as its own process in a network namespace of its own (started by
:mod:`aqm_plant.linux_net` through the data-plane helper's ``netns-exec``, which makes it
die with its parent).  ``python -m aqm_plant.linux_flows senders|receivers FD ...``: FD is
a SOCK_SEQPACKET socket to the parent; every message is one JSON object.

- **receivers**: set the namespace's TCP sysctls, listen on ``ADDRESS:PORT``, accept every
  connection and read (and discard) all it brings; every ``STATUS_PERIOD`` report how many
  connections are open and how many of them negotiated ECN (``TCP_INFO``).
- **senders**: set the sysctls; on ``{"cmd": "start", ...}`` open the flows (each at its
  start offset; ``TCP_CONGESTION`` set on the socket: a child namespace cannot choose its
  own default congestion control), keep every send buffer full (bulk senders), and every
  sample period poll each flow's ``TCP_INFO`` and report the aggregate (mean cwnd, srtt,
  packets in flight, entries into CWR / Recovery / Loss, delivered CE, retransmissions)
  with the namespace's ``TcpExt`` timeouts.  ``{"cmd": "flows", "n": N}`` starts new flows
  or resets the newest (SO_LINGER 0: a RST, as the packet model's stopped flows).

Sysctls of both namespaces (docs/plant.md, "The Linux model"): ``tcp_ecn`` 1 (0 without
ECN), ``tcp_ecn_fallback`` 0 (Linux would turn ECN off for a flow whose SYN was
retransmitted), ``tcp_no_metrics_save`` 1 (a new flow must not inherit the ssthresh of a
closed one), IPv6 off.
"""

from __future__ import annotations

import json
import os
import select
import socket
import struct
import sys
import time
from typing import Any

__all__ = ["TCP_INFO_FORMAT", "parse_tcp_info", "CA_STATES", "TcpStats", "main"]

#: struct tcp_info (include/uapi/linux/tcp.h) up to tcpi_total_rto_time (Linux 6.7): 8 u8, 24 u32,
#: 4 u64, 6 u32, 4 u64, 2 u32, 2 u64, 6 u32, 2 u16, 1 u32 (every field naturally aligned)
TCP_INFO_FORMAT = "=8B24I4Q6I4Q2I2Q6I2HI"
_TCP_INFO_FIELDS = (
    "state ca_state retransmits probes backoff options wscale flags "
    "rto ato snd_mss rcv_mss unacked sacked lost retrans fackets "
    "last_data_sent last_ack_sent last_data_recv last_ack_recv "
    "pmtu rcv_ssthresh rtt rttvar snd_ssthresh snd_cwnd advmss reordering rcv_rtt rcv_space total_retrans "
    "pacing_rate max_pacing_rate bytes_acked bytes_received segs_out segs_in "
    "notsent_bytes min_rtt data_segs_in data_segs_out "
    "delivery_rate busy_time rwnd_limited sndbuf_limited delivered delivered_ce bytes_sent bytes_retrans "
    "dsack_dups reord_seen rcv_ooopack snd_wnd rcv_wnd rehash total_rto total_rto_recoveries "
    "total_rto_time").split()
_TCP_INFO_SIZE = struct.calcsize(TCP_INFO_FORMAT)
#: tcpi_ca_state values
CA_STATES = {0: "open", 1: "disorder", 2: "cwr", 3: "recovery", 4: "loss"}
#: tcpi_options bits
TCPI_OPT_ECN, TCPI_OPT_ECN_SEEN = 8, 16
TCP_ESTABLISHED = 1
TCP_CONGESTION = getattr(socket, "TCP_CONGESTION", 13)
STATUS_PERIOD = 0.1     # receivers [s]


def parse_tcp_info(raw: bytes) -> dict[str, int]:
    """The fields of a ``TCP_INFO`` answer (a shorter answer, from an older kernel: the fields it has)."""
    if len(raw) < _TCP_INFO_SIZE:
        raw = raw + bytes(_TCP_INFO_SIZE - len(raw))
    return dict(zip(_TCP_INFO_FIELDS, struct.unpack_from(TCP_INFO_FORMAT, raw)))


def tcp_info(sock: socket.socket) -> dict[str, int]:
    return parse_tcp_info(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, _TCP_INFO_SIZE))


def set_sysctls(ecn: bool) -> None:
    """The namespace's TCP settings (this process's network namespace: /proc/sys/net is its)."""
    for path, value in (("net/ipv4/tcp_ecn", "1" if ecn else "0"), ("net/ipv4/tcp_ecn_fallback", "0"),
                        ("net/ipv4/tcp_no_metrics_save", "1"), ("net/ipv6/conf/all/disable_ipv6", "1"),
                        ("net/ipv6/conf/default/disable_ipv6", "1")):
        with open(f"/proc/sys/{path}", "w") as fh:
            fh.write(value)


def netstat_counters(names=("TCPTimeouts", "TCPSackRecovery", "TCPRenoRecovery", "TCPLossProbes")) -> dict:
    """``TcpExt`` counters of this network namespace (/proc/net/netstat)."""
    with open("/proc/net/netstat") as fh:
        lines = fh.read().splitlines()
    out = {}
    for head, vals in zip(lines[::2], lines[1::2]):
        if head.startswith("TcpExt:"):
            for k, v in zip(head.split()[1:], vals.split()[1:]):
                if k in names:
                    out[k] = int(v)
    return out


class TcpStats:
    """Entries into the congestion states, counted from each flow's polled ``tcpi_ca_state``.

    A flow enters CWR on an ECN echo (once per round trip at most: Linux ignores echoes while
    it is in CWR, Recovery or Loss), Recovery on three duplicate ACKs or SACK, Loss on a
    retransmission timeout.  Polled every sample period, so an entry is counted unless the
    flow left and re-entered the state within one period.
    """

    def __init__(self) -> None:
        self.entries = {"cwr": 0, "recovery": 0, "loss": 0}
        self._last: dict[int, int] = {}

    def update(self, key: int, ca_state: int) -> None:
        before = self._last.get(key, 0)
        if ca_state != before and CA_STATES.get(ca_state) in self.entries:
            self.entries[CA_STATES[ca_state]] += 1
        self._last[key] = ca_state

    def forget(self, key: int) -> None:
        self._last.pop(key, None)


#: the TCP_INFO fields of a flow table (:func:`flow_record`)
FLOW_FIELDS = ("state", "ca_state", "options", "backoff", "retransmits", "snd_cwnd", "snd_ssthresh", "rtt",
               "unacked", "sacked", "lost", "retrans", "total_retrans", "delivered", "delivered_ce",
               "segs_out", "data_segs_out", "data_segs_in", "bytes_acked", "bytes_received")


def flow_record(sock: socket.socket) -> dict[str, int]:
    """One flow's row of a flow table: its ports and the :data:`FLOW_FIELDS` of its TCP_INFO."""
    info = tcp_info(sock)
    row = {k: info[k] for k in FLOW_FIELDS}
    try:
        row["local_port"] = sock.getsockname()[1]
        row["peer_port"] = sock.getpeername()[1]
    except OSError:
        row["peer_port"] = 0
    return row


def _send(ctrl: socket.socket, doc: dict) -> None:
    try:
        ctrl.send(json.dumps(doc).encode(), socket.MSG_DONTWAIT)
    except BlockingIOError:
        pass            # the parent is behind: it takes the next report


def _commands(ctrl: socket.socket) -> list[dict] | None:
    """Every pending command (None: the parent is gone)."""
    out = []
    while True:
        try:
            raw = ctrl.recv(1 << 20, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return out
        except OSError:
            return None
        if not raw:
            return None
        out.append(json.loads(raw))


# ---------------------------------------------------------------------------- receivers
def receivers(ctrl: socket.socket, address: str, port: int, ecn: bool) -> int:
    set_sysctls(ecn)
    _send(ctrl, {"hello": "receivers", "pid": os.getpid()})
    while True:                          # the parent gives the address first
        raw = ctrl.recv(1 << 16)
        if not raw:
            return 0
        if json.loads(raw).get("cmd") == "listen":
            break
    lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    lsock.bind((address, port))
    lsock.listen(4096)
    lsock.setblocking(False)
    ep = select.epoll()
    ep.register(lsock.fileno(), select.EPOLLIN)
    ep.register(ctrl.fileno(), select.EPOLLIN)
    conns: dict[int, socket.socket] = {}
    sink = bytearray(1 << 18)
    _send(ctrl, {"ready": "receivers", "pid": os.getpid()})
    next_status = time.monotonic()
    while True:
        for fd, ev in ep.poll(STATUS_PERIOD):
            if fd == ctrl.fileno():
                cmds = _commands(ctrl)
                if cmds is None:
                    return 0
                if any(c.get("cmd") == "table" for c in cmds):
                    _send(ctrl, {"table": [flow_record(c) for c in conns.values()]})
            elif fd == lsock.fileno():
                while True:
                    try:
                        c, _ = lsock.accept()
                    except BlockingIOError:
                        break
                    c.setblocking(False)
                    conns[c.fileno()] = c
                    ep.register(c.fileno(), select.EPOLLIN)
            else:
                c = conns.get(fd)
                if c is None:
                    continue
                try:
                    n = c.recv_into(sink)
                except BlockingIOError:
                    continue
                except OSError:
                    n = 0
                if n == 0:
                    ep.unregister(fd)
                    conns.pop(fd).close()
        now = time.monotonic()
        if now >= next_status:
            next_status = now + STATUS_PERIOD
            infos = [tcp_info(c) for c in conns.values()]
            _send(ctrl, {"connections": len(infos),
                         "ecn": sum(1 for i in infos if i["options"] & TCPI_OPT_ECN),
                         "ecn_seen": sum(1 for i in infos if i["options"] & TCPI_OPT_ECN_SEEN)})


# ---------------------------------------------------------------------------- senders
class Senders:
    """The bulk TCP senders of one plant (see the module docstring)."""

    CHUNK = bytes(1 << 16)

    def __init__(self, ctrl: socket.socket, address: str, port: int, cc: str, period: float) -> None:
        self.ctrl, self.address, self.port, self.cc, self.period = ctrl, address, port, cc, period
        self.ep = select.epoll()
        self.ep.register(ctrl.fileno(), select.EPOLLIN)
        self.flows: list[socket.socket] = []      # open, oldest first
        self.pending: list[float] = []            # start times [monotonic s] not yet reached
        self.stats = TcpStats()
        self.closed = {"delivered_ce": 0, "total_retrans": 0, "bytes_acked": 0}
        self.connect_errors = 0

    def open_flow(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.IPPROTO_TCP, TCP_CONGESTION, self.cc.encode())
        s.setblocking(False)
        try:
            s.connect((self.address, self.port))
        except BlockingIOError:
            pass
        self.flows.append(s)
        self.ep.register(s.fileno(), select.EPOLLOUT)

    def close_flow(self, s: socket.socket) -> None:
        info = tcp_info(s)
        for k in self.closed:
            self.closed[k] += info[k]
        self.stats.forget(s.fileno())
        self.ep.unregister(s.fileno())
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))   # RST
        s.close()

    def set_count(self, n: int) -> None:
        """Reach ``n`` flows: start new ones now, or stop the waiting, then the newest."""
        have = len(self.flows) + len(self.pending)
        now = time.monotonic()
        self.pending += [now] * max(0, n - have)
        while len(self.flows) + len(self.pending) > n:
            if self.pending:
                self.pending.pop()
            else:
                self.close_flow(self.flows.pop())

    def command(self, c: dict) -> None:
        if c.get("cmd") == "start":
            t0 = c["t0_ns"] * 1e-9
            self.pending = sorted(t0 + float(x) for x in c["offsets"])
        elif c.get("cmd") == "flows":
            self.set_count(int(c["n"]))
        elif c.get("cmd") == "table":
            _send(self.ctrl, {"table": [flow_record(s) for s in self.flows]})

    def fill(self, fd: int) -> None:
        s = next((f for f in self.flows if f.fileno() == fd), None)
        if s is None:
            return
        try:
            while s.send(self.CHUNK) > 0:
                pass
        except BlockingIOError:
            pass
        except OSError:
            self.connect_errors += 1        # refused or reset: replaced by a new flow
            self.flows.remove(s)
            self.stats.forget(fd)
            self.ep.unregister(fd)
            s.close()
            self.pending.append(time.monotonic() + 1.0)

    def report(self) -> None:
        est = ecn = 0
        cwnd = rtt = inflight = 0.0
        totals = dict(self.closed)
        for s in self.flows:
            i = tcp_info(s)
            self.stats.update(s.fileno(), i["ca_state"])
            for k in totals:
                totals[k] += i[k]
            if i["state"] == TCP_ESTABLISHED:
                est += 1
                ecn += bool(i["options"] & TCPI_OPT_ECN)
                cwnd += i["snd_cwnd"]
                rtt += i["rtt"] * 1e-6
                inflight += i["unacked"] - i["sacked"] - i["lost"] + i["retrans"]
        doc = {"t_ns": time.monotonic_ns(), "flows": len(self.flows) + len(self.pending),
               "established": est, "ecn": ecn, "cwnd": cwnd / est if est else None, "rtt": rtt / est if est else None,
               "inflight": inflight / est if est else None, "connect_errors": self.connect_errors,
               **{f"{k}_entries": v for k, v in self.stats.entries.items()}, **totals,
               **netstat_counters()}
        _send(self.ctrl, doc)

    def run(self) -> int:
        _send(self.ctrl, {"hello": "senders", "pid": os.getpid()})
        next_report = time.monotonic()
        while True:
            now = time.monotonic()
            wait = next_report - now
            if self.pending:
                wait = min(wait, self.pending[0] - now)
            for fd, ev in self.ep.poll(max(wait, 0.0)):
                if fd == self.ctrl.fileno():
                    cmds = _commands(self.ctrl)
                    if cmds is None:
                        return 0
                    for c in cmds:
                        self.command(c)
                else:
                    self.fill(fd)
            now = time.monotonic()
            while self.pending and self.pending[0] <= now:
                self.pending.pop(0)
                self.open_flow()
            if now >= next_report:
                next_report += self.period
                if next_report < now:            # behind (a stall): report from now on
                    next_report = now + self.period
                self.report()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    role, fd = args[0], int(args[1])
    ctrl = socket.socket(fileno=fd)
    opts: dict[str, Any] = json.loads(args[2])
    if role == "receivers":
        return receivers(ctrl, opts["address"], opts["port"], opts["ecn"])
    set_sysctls(opts["ecn"])
    return Senders(ctrl, opts["address"], opts["port"], opts["cc"], opts["period"]).run()


if __name__ == "__main__":
    raise SystemExit(main())
