"""ROS 2 PointCloud2 over DDS (cyclonedds, loopback only): wire format and a publisher in another
process."""

from __future__ import annotations

import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

from deploy import dds  # noqa: E402
from mardpg_core.spec import DEFAULT_SPEC  # noqa: E402


def _cdr_string(s: str) -> bytes:
    b = s.encode() + b"\0"
    return struct.pack("<I", len(b)) + b


def _pad(buf: bytes, align: int) -> bytes:
    return buf + b"\0" * (-(len(buf) - 4) % align)  # alignment counts from after the 4-byte header


def test_pointcloud2_is_plain_cdr_as_ros2_sends_it():
    # written from the ROS 2 .msg definitions and the CDR rules (XCDR1, little endian)
    msg = dds.make_pointcloud2(np.array([[1.0, 2.0, 3.0]]), 7.25, frame_id="lidar")
    want = b"\x00\x01\x00\x00" + struct.pack("<iI", 7, 250_000_000) + _cdr_string("lidar")
    want = _pad(want, 4) + struct.pack("<III", 1, 1, 3)
    for k, n in enumerate("xyz"):
        want = _pad(want, 4) + _cdr_string(n)
        want = _pad(want, 4) + struct.pack("<I", 4 * k) + bytes([7])
        want = _pad(want, 4) + struct.pack("<I", 1)
    want += b"\x00"  # is_bigendian
    want = (
        _pad(want, 4)
        + struct.pack("<II", 12, 12)
        + struct.pack("<I", 12)
        + struct.pack("<3f", 1, 2, 3)
    )
    want += b"\x01"  # is_dense
    assert msg.serialize() == want
    types = dds._types()
    assert types["PointCloud2"].__idl_typename__ == "sensor_msgs::msg::dds_::PointCloud2_"
    assert types["Header"].__idl_typename__ == "std_msgs::msg::dds_::Header_"
    assert types["Time"].__idl_typename__ == "builtin_interfaces::msg::dds_::Time_"
    assert types["PointField"].__idl_typename__ == "sensor_msgs::msg::dds_::PointField_"
    assert dds.ros2_topic("/uav0/points") == "rt/uav0/points"
    with pytest.raises(ValueError, match="topic name"):
        dds.ros2_topic("/")


def test_sensor_data_qos():
    from cyclonedds.core import Policy

    q = dds.sensor_data_qos()
    assert q[Policy.Reliability] == Policy.Reliability.BestEffort
    assert q[Policy.History] == Policy.History.KeepLast(5)
    assert q[Policy.Durability] == Policy.Durability.Volatile


_PUBLISHER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from deploy import dds
    from mardpg_core.spec import DEFAULT_SPEC, ray_directions_body
    pub = dds.PointCloud2Publisher(sys.argv[1])
    t = time.monotonic()
    while pub.matched() == 0 and time.monotonic() - t < 20:
        time.sleep(0.02)
    dist = np.linspace(1.0, 9.0, DEFAULT_SPEC.n_rays)
    for k in range(100):
        pts = ray_directions_body(DEFAULT_SPEC) * dist[:, None]
        pts = np.vstack([pts, [[-2.0, 0.0, 0.0]]])  # a return behind the vehicle: in no cone
        pub.publish(dds.make_pointcloud2(pts, time.time()))
        time.sleep(0.05)
""")


def test_cloud_from_another_process_becomes_25_readings(tmp_path):
    topic = f"test_{int(time.time() * 1e6) % 10**9}/points"
    src = dds.DdsPointCloudSource(DEFAULT_SPEC, topic=topic)
    proc = subprocess.Popen([sys.executable, "-c", _PUBLISHER, topic])
    try:
        t_end = time.monotonic() + 30.0
        src.poll()
        frame = src.read(time.monotonic(), 2.0)
        while not frame.valid and time.monotonic() < t_end:
            time.sleep(0.02)
            src.poll()
            frame = src.read(time.monotonic(), 2.0)
    finally:
        proc.kill()
        proc.wait()
    assert frame.valid, frame.reason
    assert src.received >= 1 and src.topic == "rt/" + topic
    assert np.allclose(frame.range_m, np.linspace(1.0, 9.0, 25), atol=1e-5)
    assert frame.stamp_s == pytest.approx(time.time(), abs=30.0)
    # nothing more arrives: the frame goes stale and holds, counted
    time.sleep(0.1)
    f = src.read(time.monotonic(), 0.05)
    assert not f.valid and f.key == "stale" and "stale" in f.reason
    src.close()
