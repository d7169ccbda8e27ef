"""The mavlink range source: DISTANCE_SENSOR from any component or a second link, mapped by
direction."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from deploy import mavlink_io as mio
from deploy.distance_sensors import MavlinkRangeSource, orientation_direction_frd
from mardpg_core.frames import ray_quaternions_frd
from mardpg_core.spec import DEFAULT_SPEC, Spec

mavlink = mio.mavlink
# one horizontal row, FLU yaw (left positive): right 90, right 45, ahead, left 45, left 90
FAN = Spec(ray_yaw_deg=(-90.0, -45.0, 0.0, 45.0, 90.0), ray_pitch_deg=(0.0,))
# MAV_SENSOR_ORIENTATION of those directions (yaw is clockwise seen from above: right positive)
FAN_ORIENT = (2, 1, 0, 7, 6)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Producer:
    """DISTANCE_SENSOR as a rangefinder board sends it: pymavlink's encoder, then the wire bytes."""

    def __init__(self, sysid: int = 1, compid: int = 158):
        self.tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True

    def msg(
        self,
        i: int,
        cm: int,
        orientation: int,
        q=(0.0, 0.0, 0.0, 0.0),
        mn: int = 10,
        mx: int = 1200,
        quality: int = 100,
    ):
        m = self.tx.distance_sensor_encode(
            0, mn, mx, cm, 0, i, orientation, 255, 0.0, 0.0, [float(x) for x in q], quality
        )
        out = self.rx.parse_buffer(m.pack(self.tx))
        assert out and len(out) == 1
        return out[0]


def test_orientation_enum_directions():
    assert np.allclose(orientation_direction_frd(0), [1, 0, 0])  # forward
    assert np.allclose(orientation_direction_frd(2), [0, 1, 0])  # YAW_90: right
    assert np.allclose(orientation_direction_frd(6), [0, -1, 0])  # YAW_270: left
    assert np.allclose(orientation_direction_frd(24), [0, 0, -1])  # PITCH_90: up (FRD z down)
    assert np.allclose(orientation_direction_frd(25), [0, 0, 1])  # PITCH_270: down
    assert np.allclose(
        orientation_direction_frd(9), orientation_direction_frd(1)
    )  # roll moves no axis
    assert orientation_direction_frd(100) is None and orientation_direction_frd(77) is None


def test_enum_sensors_from_a_board_map_onto_rays_and_an_altimeter_is_ignored():
    p = Producer(compid=158)  # MAV_COMP_ID_PERIPHERAL: a rangefinder board beside the autopilot
    src = MavlinkRangeSource(FAN)
    cm = (150, 250, 350, 450, 1500)  # the last one above max_distance: no return
    for i, o in enumerate(FAN_ORIENT):
        src.on_distance_sensor(p.msg(i, cm[i], o), 0.0)
    src.on_distance_sensor(p.msg(9, 300, 25), 0.0)  # downward altimeter: no ray there
    f = src.read(0.05, 0.3)
    assert f.valid and np.allclose(f.range_m, [1.5, 2.5, 3.5, 4.5, 10.0])
    assert src.no_returns == 1
    assert src.ignored_ids == {"DISTANCE_SENSOR id 9 (component 158)"}
    # one sensor goes silent: stale, counted, named with its component
    for i, o in enumerate(FAN_ORIENT[:4]):
        src.on_distance_sensor(p.msg(i, 200, o), 0.3)
    f = src.read(0.4, 0.3)
    assert not f.valid and f.reason.startswith("DISTANCE_SENSOR id 4 (component 158) stale")
    src.on_distance_sensor(p.msg(2, 65535, 0), 0.45)
    src.on_distance_sensor(p.msg(4, 300, 6), 0.45)
    f = src.read(0.5, 0.3)
    assert f.reason == "DISTANCE_SENSOR id 2 (component 158) reading is unknown (65535)"
    assert f.key == "unknown"


def test_custom_quaternions_any_id_order():
    p = Producer(compid=1)  # the autopilot forwarding its rangefinders
    src = MavlinkRangeSource(DEFAULT_SPEC)
    q = ray_quaternions_frd(DEFAULT_SPEC)
    order = np.random.default_rng(0).permutation(25)
    for sid, ray in enumerate(order):  # sensor ids unrelated to ray indices
        src.on_distance_sensor(p.msg(sid, 100 + 20 * int(ray), 100, q[ray], mn=0, mx=1000), 0.0)
    f = src.read(0.0, 0.3)
    assert f.valid and np.allclose(f.range_m, 1.0 + 0.2 * np.arange(25))


def test_fewer_sensors_than_rays_refused_naming_the_uncovered_rays():
    p = Producer()
    src = MavlinkRangeSource(DEFAULT_SPEC, settle_s=2.0)
    q = ray_quaternions_frd(DEFAULT_SPEC)
    covered = [10, 11, 12, 13, 14]  # only the horizontal row
    for t in np.arange(0.0, 2.5, 0.05):
        for k in covered:
            src.on_distance_sensor(p.msg(k, 500, 100, q[k], mn=0, mx=1000), float(t))
        if t < 1.9:
            assert src.setup_error is None and not src.ready  # more sensors may still appear
    err = src.setup_error
    assert err is not None and "\n" not in err
    assert (
        "leave 20 of its 25 rays uncovered" in err and "0 (-60/-45)" in err and "24 (60/45)" in err
    )
    assert "12 (" not in err
    assert src.refusal() == err and src.read(2.5, 0.3).key == "layout"


def test_wide_beams_cover_nearby_sensors_nearest_wins_and_short_sensors_are_refused():
    wide = Spec(ray_yaw_deg=FAN.ray_yaw_deg, ray_pitch_deg=(0.0,), ray_cone_half_angle_deg=20.0)
    p = Producer()
    src = MavlinkRangeSource(wide)
    for i, o in enumerate(FAN_ORIENT):
        src.on_distance_sensor(p.msg(i, 800, o), 0.0)
    # a sensor 10 deg right of ahead (custom quaternion about FRD z): inside the ahead ray's 20 deg
    # cone
    a = math.radians(10.0)
    src.on_distance_sensor(p.msg(7, 240, 100, (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))), 0.0)
    f = src.read(0.0, 0.3)
    assert f.valid and np.allclose(f.range_m, [8.0, 8.0, 2.4, 8.0, 8.0])
    short = MavlinkRangeSource(FAN)
    short.on_distance_sensor(p.msg(0, 100, 0, mx=400), 0.0)  # a 4 m sonar for a 10 m model
    assert "range [10, 400] cm does not cover the model's spec [0, 1000] cm" in short.setup_error


def test_second_link_rangefinder_array(tmp_path):
    port = free_udp_port()
    src = MavlinkRangeSource(FAN, connect=f"udpin:127.0.0.1:{port}")
    board = mio.connect(f"udpout:127.0.0.1:{port}", source_system=42, source_component=158)
    try:
        t_end = time.monotonic() + 5.0
        src.poll(0.0)
        f = src.read(0.0, 0.5)
        k = 0
        while not f.valid and time.monotonic() < t_end:
            for i, o in enumerate(FAN_ORIENT):
                board.mav.distance_sensor_send(k, 20, 1000, 300 + 100 * i, 0, i, o, 255)
            time.sleep(0.02)
            k += 1
            src.poll(0.0)
            f = src.read(0.0, 0.5)
    finally:
        board.close()
        src.close()
    assert f.valid and np.allclose(f.range_m, [3.0, 4.0, 5.0, 6.0, 7.0])
    assert src.labels[0] == "DISTANCE_SENSOR id 0 (component 158, system 42 on the sensor link)"


def test_bad_quaternion_refused():
    src = MavlinkRangeSource(DEFAULT_SPEC)
    src.on_distance_sensor(Producer().msg(3, 100, 100, (0, 0, 0, 0)), 0.0)
    assert "no valid quaternion" in src.setup_error


@pytest.mark.parametrize("orientation, missing", [(0, "[0, 1, 3, 4]"), (25, "[0, 1, 2, 3, 4]")])
def test_unready_until_every_ray_is_read(orientation, missing):
    src = MavlinkRangeSource(FAN)
    src.on_distance_sensor(Producer().msg(0, 100, orientation), 0.0)
    f = src.read(0.0, 0.3)
    assert (
        not f.valid
        and f.key == "not_ready"
        and f.reason == f"no DISTANCE_SENSOR for rays {missing}"
    )
