"""Cost of one take: rclpy's take_message vs the GID take (aqm_common.publisher_gid), side by side.

    scripts/isolated .venv/bin/python bench/gid_take.py

2000 PointStamped messages queued, then taken to the end by each subscription handle, 5
interleaved rounds (the order alternates); prints the median per message and the ratio.
"""
import statistics, time
import rclpy
from rclpy.qos import QoSProfile
from geometry_msgs.msg import PointStamped
from aqm_common.publisher_gid import create_subscription_with_publisher_gid

rclpy.init()
pub_node = rclpy.create_node("bench_pub")
sub_node = rclpy.create_node("bench_sub")
qos = QoSProfile(depth=5000)
std = sub_node.create_subscription(PointStamped, "bench_q", lambda m, i: None, qos)
gid = create_subscription_with_publisher_gid(sub_node, PointStamped, "bench_q", lambda m, i: None, qos)
pub = pub_node.create_publisher(PointStamped, "bench_q", qos)
time.sleep(1.0)
N = 2000
res = {"rclpy take_message": [], "GID take (ctypes)": []}
for rnd in range(5):
    msg = PointStamped()
    for k in range(N):
        msg.point.x = float(k)
        pub.publish(msg)
    time.sleep(0.5)
    order = [("rclpy take_message", std), ("GID take (ctypes)", gid)]
    if rnd % 2:
        order.reverse()
    for name, sub in order:
        n = 0
        t0 = time.perf_counter()
        while sub.handle.take_message(PointStamped, False) is not None:
            n += 1
        dt = time.perf_counter() - t0
        res[name].append(dt / max(n, 1) * 1e6)
        assert n == N, (name, n)
for name, v in res.items():
    print(f"{name:22s} median {statistics.median(v):6.2f} us per message (rounds: {', '.join(f'{x:.2f}' for x in v)})")
ratio = [g / s for g, s in zip(res["GID take (ctypes)"], res["rclpy take_message"])]
print(f"ratio GID / rclpy: median {statistics.median(ratio):.2f} (min {min(ratio):.2f}, max {max(ratio):.2f})")
