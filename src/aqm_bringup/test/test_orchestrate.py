"""StackRun's view of the simulated time: the plant's, whatever else is on the queue topic."""

from types import SimpleNamespace

import pytest

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from aqm_bringup.orchestrate import StackRun  # noqa: E402
from aqm_bringup.stack_config import find_config  # noqa: E402


class LatestOnly:
    """What StackRun reads of the recorder: the latest message per topic."""

    def __init__(self, path) -> None:
        self.path = path
        self.data: dict[str, bytes] = {}

    def latest(self, topic, msg_type):
        from rclpy.serialization import deserialize_message
        data = self.data.get(topic)
        return deserialize_message(data, msg_type) if data is not None else None

    def latest_bytes(self, topic):
        return self.data.get(topic)


def telemetry(t: float) -> bytes:
    return serialize_message(DiagnosticArray(status=[DiagnosticStatus(values=[
        KeyValue(key="t", value=repr(t)), KeyValue(key="q", value="100.0"),
        KeyValue(key="p", value="0.1")])]))


def sample(t: float) -> bytes:
    msg = PointStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(t), int(round((t - int(t)) * 1e9))
    return serialize_message(msg)


@pytest.mark.parametrize("decimation, window", [(1, 0.02), (10, 0.11)])
def test_a_stray_stamp_on_the_queue_topic_does_not_move_the_run_s_time(tmp_path, decimation, window):
    recorder = LatestOnly(tmp_path / "run.mcap")
    run = StackRun(find_config("paper_example.yaml"), tmp_path, {}, duration=50.0,
                   overrides={"aqm_plant": {"telemetry_decimation": decimation}},
                   session=SimpleNamespace(recorder=recorder), log=lambda line: None)
    assert run._stamp_window == pytest.approx(window)
    run._sample_topic, run._telemetry_topic, run._diagnostic_type = "/q", "/tel", DiagnosticArray
    recorder.data["/q"] = sample(11.5)          # before any telemetry: not the plant's time yet
    run._poll_telemetry()
    assert run._t_sim == 0.0
    recorder.data["/tel"] = telemetry(11.5)
    for stray in (21.5, float(2**31 - 1), 1.5):   # 10 s ahead, 2^31 - 1 s, 10 s back
        recorder.data["/q"] = sample(stray)
        run._poll_telemetry()
        assert run._t_sim == 11.5
    # the plant's own sample after its (decimated) telemetry: within the window, it counts
    recorder.data["/q"] = sample(11.5 + (decimation - 1) * 0.01)
    run._poll_telemetry()
    assert run._t_sim == pytest.approx(11.5 + (decimation - 1) * 0.01)


def test_a_restarted_plant_s_time_is_the_run_s_time_again(tmp_path):
    """The telemetry's time goes back only when the plant was restarted: the run follows it
    (with the largest time seen so far the run took the new plant for stuck)."""
    recorder = LatestOnly(tmp_path / "run.mcap")
    run = StackRun(find_config("paper_example.yaml"), tmp_path, {}, duration=50.0,
                   session=SimpleNamespace(recorder=recorder), log=lambda line: None)
    run._sample_topic, run._telemetry_topic, run._diagnostic_type = "/q", "/tel", DiagnosticArray
    for t in (40.18, 40.19, 0.0, 0.01, 2.5):
        recorder.data["/tel"], recorder.data["/q"] = telemetry(t), sample(t)
        run._poll_telemetry()
        assert run._t_sim == pytest.approx(t, abs=1e-9)
