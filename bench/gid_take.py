"""Cost of one take: rclpy's take_message vs the GID take (aqm_common.publisher_gid), side by side.

    scripts/isolated .venv/bin/python bench/gid_take.py

2000 PointStamped messages queued, then taken to the end by each subscription handle, 5
interleaved rounds (the order rotates); prints the median per message and the ratio to
rclpy's own take.  Four ways:

- ``rclpy take_message``: what a plain rclpy subscription does (a message object);
- ``GID take + deserialize``: the controller's take until issue 19 (rcl's serialised
  take through ctypes for the publisher's GID, then rclpy's ``deserialize_message``);
- ``GID take, raw``: the same take, the CDR bytes as they are;
- ``GID take, raw + cdr read``: and the fields read with :func:`aqm_common.cdr.read_point_stamped`
  (the controller since issue 19).
"""
import statistics
import time

import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message

from aqm_common.cdr import read_point_stamped
from aqm_common.publisher_gid import create_subscription_with_publisher_gid

rclpy.init()
pub_node = rclpy.create_node("bench_pub")
sub_node = rclpy.create_node("bench_sub")
qos = QoSProfile(depth=5000)
std = sub_node.create_subscription(PointStamped, "bench_q", lambda m, i: None, qos)
gid = create_subscription_with_publisher_gid(sub_node, PointStamped, "bench_q", lambda m, i: None, qos)
gid_raw = create_subscription_with_publisher_gid(sub_node, PointStamped, "bench_q", lambda m, i: None, qos,
                                                 raw=True)
gid_cdr = create_subscription_with_publisher_gid(sub_node, PointStamped, "bench_q", lambda m, i: None, qos,
                                                 raw=True)
pub = pub_node.create_publisher(PointStamped, "bench_q", qos)
time.sleep(1.0)
N = 2000
WAYS = [("rclpy take_message", std, False, None),
        ("GID take + deserialize", gid, True, lambda d: deserialize_message(d, PointStamped)),
        ("GID take, raw", gid_raw, True, None),
        ("GID take, raw + cdr read", gid_cdr, True, read_point_stamped)]
res = {name: [] for name, *_ in WAYS}
for rnd in range(5):
    msg = PointStamped()
    for k in range(N):
        msg.point.x = float(k)
        pub.publish(msg)
    time.sleep(0.5)
    order = WAYS[rnd % len(WAYS):] + WAYS[:rnd % len(WAYS)]
    for name, sub, raw, then in order:
        n = 0
        t0 = time.perf_counter()
        while True:
            got = sub.handle.take_message(PointStamped, raw)
            if got is None:
                break
            if then is not None:
                then(got[0])
            n += 1
        dt = time.perf_counter() - t0
        res[name].append(dt / max(n, 1) * 1e6)
        assert n == N, (name, n)
base = res["rclpy take_message"]
for name, v in res.items():
    ratio = [x / b for x, b in zip(v, base)]
    print(f"{name:26s} median {statistics.median(v):6.2f} us per message (rounds: "
          f"{', '.join(f'{x:.2f}' for x in v)}); / rclpy's: median {statistics.median(ratio):.2f} "
          f"({min(ratio):.2f}-{max(ratio):.2f})")
