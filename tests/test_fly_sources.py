"""``mardpg fly --sensors``: the runtime flies from a rangefinder board on a second link and from a
ROS 2 point cloud over DDS, against the mock autopilot (real sockets, runtime in a subprocess)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_deploy_runtime import (
    Fly,
    first_flying_after,
    first_hold_after,
    flying,
    free_udp_port,
    wait_until,
)

from deploy import mavlink_io as mio
from hil.mock_autopilot import MockThread
from mardpg_core.spec import DEFAULT_SPEC


def test_rangefinder_array_on_a_second_link(models, tmp_path):
    # the autopilot link carries no DISTANCE_SENSOR; a board (system 7, component 158) sends the
    # fan on its own port, in shuffled ids
    port, board_port = free_udp_port(), free_udp_port()
    board = mio.connect(f"udpout:127.0.0.1:{board_port}", source_system=7, source_component=158)
    ids = np.random.default_rng(1).permutation(DEFAULT_SPEC.n_rays)
    sent = [0]

    def to_board(msg):
        if msg.get_type() != "DISTANCE_SENSOR":
            return msg
        board.mav.distance_sensor_send(
            msg.time_boot_ms,
            msg.min_distance,
            msg.max_distance,
            msg.current_distance,
            0,
            int(ids[msg.id]),
            msg.orientation,
            255,
            0.0,
            0.0,
            msg.quaternion,
            msg.signal_quality,
        )
        sent[0] += 1
        return None

    goal = np.array([12.0, 4.0, -3.0])
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        mock.vehicle.outgoing_hook = to_board
        fly = Fly(
            tmp_path,
            port,
            models["greedy"],
            "12,4,-3",
            "--sensor-connect",
            f"udpin:127.0.0.1:{board_port}",
        )
        try:
            assert wait_until(lambda: np.linalg.norm(mock.vehicle.pos_ned - goal) < 2.3, 30.0), (
                fly.output
            )
        finally:
            fly.stop()
            board.close()
    s = fly.summary()
    assert sent[0] > 25 * 20
    assert [t["to"] for t in s["transitions"]][:5] == [
        "PREFLIGHT",
        "SET_MODE",
        "ARMING",
        "CLIMB",
        "POLICY",
    ]


def test_too_few_sensors_refused_before_take_off(models, tmp_path):
    port = free_udp_port()
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        # only the horizontal row (rays 10..14) reaches the runtime
        mock.vehicle.outgoing_hook = lambda m: (
            m if m.get_type() != "DISTANCE_SENSOR" or 10 <= m.id < 15 else None
        )
        fly = Fly(tmp_path, port, models["greedy"], "10,0,-2")
        try:
            code = fly.proc.wait(timeout=25)
        finally:
            fly.stop()
    assert code == 2
    line = [ln for ln in fly.output.splitlines() if "error:" in ln]
    assert len(line) == 1 and "leave 20 of its 25 rays uncovered" in line[0], fly.output
    assert "0 (-60/-45)" in line[0] and "ARMING" not in fly.output


def test_flies_from_a_ros2_point_cloud(models, tmp_path):
    pytest.importorskip("cyclonedds")
    from deploy.dds import PointCloud2Publisher, make_pointcloud2

    port = free_udp_port()
    topic = f"fly{port}/points"
    pub = PointCloud2Publisher(topic)
    stop = threading.Event()
    # a dense cloud of open space (every beam at the maximum range) and one return 2 m behind
    yaw, pitch = np.meshgrid(
        np.radians(np.arange(-64, 65, 2.0)), np.radians(np.arange(-48, 49, 2.0))
    )
    beams = np.stack(
        [np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1
    ).reshape(-1, 3)
    cloud = np.vstack([beams * DEFAULT_SPEC.range_max_m, [[-2.0, 0.0, 0.0]]])

    paused = threading.Event()

    def publish():
        while not stop.is_set():
            if not paused.is_set():
                pub.publish(make_pointcloud2(cloud, time.time()))
            time.sleep(0.05)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    with MockThread(f"udpout:127.0.0.1:{port}") as mock:
        mock.vehicle.outgoing_hook = lambda m: None if m.get_type() == "DISTANCE_SENSOR" else m
        fly = Fly(
            tmp_path,
            port,
            models["greedy"],
            "300,-40,-3",
            "--sensors",
            "pointcloud",
            "--cloud-topic",
            topic,
            "--cloud-min-points",
            str(len(cloud)),
        )
        try:
            assert wait_until(lambda: flying(mock), 30.0), fly.output
            t0 = time.monotonic()
            paused.set()  # the sensor stops: its last cloud goes stale and the runtime holds
            hold = wait_until(lambda: first_hold_after(mock, t0), 3.0)
            assert hold is not None and hold[0] - t0 < 1.0, fly.output[-2000:]
            t1 = time.monotonic()
            paused.clear()
            assert wait_until(lambda: first_flying_after(mock, t1), 3.0), fly.output[-2000:]
        finally:
            stop.set()
            th.join()
            pub.close()
            fly.stop()
    assert "state POLICY -> HOLD: point cloud stamp" in fly.output and "(stale)" in fly.output
    s = fly.summary()
    assert "pointcloud ranges fill the 25 rays" in s["transitions"][0]["reason"]
    assert s["counts"]["hold_reasons"]["stale"] >= 1
    assert (
        s["counts"]["no_return_readings"] >= 25 * 10
    )  # open space: every ray at the maximum range


@pytest.mark.parametrize(
    "extra, message",
    [
        (
            ["--sensors", "pointcloud", "--sensor-connect", "udpin:0.0.0.0:14660"],
            "--sensor-connect is a second",
        ),
        (["--cloud-min-points", "0"], "--cloud-min-points must be >= 1"),
        (["--sensors", "pointcloud", "--cloud-topic", "/"], "ROS 2 topic name must be non-empty"),
    ],
)
def test_bad_source_arguments_one_line(tmp_path, extra, message):
    import argparse

    from mardpg_nav.commands import fly

    p = argparse.ArgumentParser()
    fly.configure(p)
    args = p.parse_args(
        ["--model", "memplan", "--goal", "1,2,-3", "--geofence=-50,-50,-30,50,50,0", *extra]
    )
    with pytest.raises(ValueError, match=message):
        fly.setup_from_args(args)
