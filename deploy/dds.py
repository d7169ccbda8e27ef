"""ROS 2's transport without a ROS install: ``sensor_msgs/PointCloud2`` over DDS (Cyclone DDS).

A ROS 2 topic ``/<name>`` is the DDS topic ``rt/<name>`` whose type is the message's
IDL struct, named ``<pkg>::msg::dds_::<Msg>_``, encoded as XCDR1 (plain CDR). The
types below are the ROS 2 message definitions (``builtin_interfaces/Time``,
``std_msgs/Header``, ``sensor_msgs/PointField``, ``sensor_msgs/PointCloud2``) written
with ``cyclonedds.idl``, so a ROS 2 LiDAR or depth-camera driver's topic (rmw_cyclonedds
or any DDS-interoperable rmw) is read as it is published. QoS: ROS 2's sensor-data
profile (``rmw_qos_profile_sensor_data``): best effort, keep last 5, volatile.

Needs the optional extra ``mardpg-nav[ros2]`` (the ``cyclonedds`` wheel); imported
lazily, so ``deploy/`` runs without it. :func:`loopback_config` is a CycloneDDS
configuration that keeps all traffic on the loopback interface (no multicast, the
peer 127.0.0.1): the companion-local case, and the one tests and HIL use.
"""

from __future__ import annotations

import os

import numpy as np

from deploy.pointcloud import FLOAT32, PointCloudSource
from deploy.ranges import RangeFrame

SENSOR_DATA_DEPTH = 5
LOOPBACK_XML = (
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='lo'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>100</MaxAutoParticipantIndex>"
    "<Peers><Peer address='127.0.0.1'/></Peers></Discovery></Domain></CycloneDDS>"
)


def loopback_config() -> None:
    """Point CycloneDDS at the loopback interface unless ``CYCLONEDDS_URI`` is set already.

    Must run before the first participant is created (the configuration is read then)."""
    os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK_XML)


def ros2_topic(name: str) -> str:
    """ROS 2 topic ``/points`` or ``points`` -> DDS topic ``rt/points``."""
    name = name.strip("/")
    if not name or any(c.isspace() for c in name):
        raise ValueError(f"ROS 2 topic name must be non-empty without spaces, got {name!r}")
    return "rt/" + name


def _types():
    """The IDL types of :mod:`deploy.ros2_msgs` (imported on first use: cyclonedds is optional)."""
    try:
        from deploy import ros2_msgs
    except ImportError as e:
        raise ImportError(
            f"the pointcloud source's ROS 2 transport needs cyclonedds ({e}): "
            "pip install 'mardpg-nav[ros2]'"
        ) from None
    return vars(ros2_msgs)


def sensor_data_qos():
    """ROS 2's sensor-data QoS: best effort, keep last 5, volatile."""
    from cyclonedds.core import Policy
    from cyclonedds.qos import Qos

    return Qos(
        Policy.Reliability.BestEffort,
        Policy.History.KeepLast(SENSOR_DATA_DEPTH),
        Policy.Durability.Volatile,
    )


def make_pointcloud2(points_xyz: np.ndarray, stamp_s: float, frame_id: str = "base_link"):
    """A dense PointCloud2 of FLOAT32 x, y, z (point_step 12, one row) from ``(n, 3)`` points."""
    t = _types()
    pts = np.ascontiguousarray(np.asarray(points_xyz, dtype="<f4").reshape(-1, 3))
    sec = int(np.floor(stamp_s))
    nsec = min(int(round((stamp_s - sec) * 1e9)), 999_999_999)
    fields = [
        t["PointField"](name=n, offset=4 * k, datatype=FLOAT32, count=1)
        for k, n in enumerate("xyz")
    ]
    return t["PointCloud2"](
        header=t["Header"](stamp=t["Time"](sec=sec, nanosec=nsec), frame_id=frame_id),
        height=1,
        width=len(pts),
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=12 * len(pts),
        data=pts.tobytes(),
        is_dense=True,
    )


def ros_domain_id() -> int:
    """``ROS_DOMAIN_ID`` (ROS 2's DDS domain, default 0)."""
    text = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
    if not text.isdigit() or int(text) > 232:
        raise ValueError(f"ROS_DOMAIN_ID must be an integer in 0..232, got {text!r}")
    return int(text)


class _Endpoint:
    def __init__(self, topic: str, domain_id: int | None = None):
        loopback_config()
        domain_id = ros_domain_id() if domain_id is None else domain_id
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.topic import Topic

        self.qos = sensor_data_qos()
        self.participant = DomainParticipant(domain_id)
        self.topic = Topic(
            self.participant, ros2_topic(topic), _types()["PointCloud2"], qos=self.qos
        )


class PointCloud2Publisher(_Endpoint):
    """Publishes PointCloud2 on ``rt/<topic>`` (what a ROS 2 driver does; HIL and tests use it)."""

    def __init__(self, topic: str, domain_id: int | None = None):
        super().__init__(topic, domain_id)
        from cyclonedds.pub import DataWriter

        self.writer = DataWriter(self.participant, self.topic, qos=self.qos)

    def publish(self, msg) -> None:
        self.writer.write(msg)

    def close(self) -> None:
        """Delete the DDS entities now (deleting a participant blocks for a moment: do it here,
        not whenever the garbage collector gets to it)."""
        import gc

        self.writer = self.topic = self.participant = None
        gc.collect()

    def matched(self) -> int:
        """Subscriptions discovered so far."""
        return len(self.writer.get_matched_subscriptions())


class DdsPointCloudSource(PointCloudSource):
    """:class:`PointCloudSource` fed from a ROS 2 PointCloud2 topic: each :meth:`poll` takes
    every sample received since the last and reduces the newest."""

    def __init__(self, spec, topic: str = "points", domain_id: int | None = None, **kw):
        super().__init__(spec, **kw)
        from cyclonedds.sub import DataReader

        self.endpoint = _Endpoint(topic, domain_id)
        self.reader = DataReader(
            self.endpoint.participant, self.endpoint.topic, qos=self.endpoint.qos
        )
        self.topic = ros2_topic(topic)
        self.received = 0

    def poll(self, now_s: float | None = None) -> None:
        samples = self.reader.take(N=SENSOR_DATA_DEPTH)
        valid = [s for s in samples if s is not None and hasattr(s, "header")]
        if valid:
            self.received += len(valid)
            self.push_cloud(valid[-1])

    def wait_for(self, stamp_s: float, timeout_s: float) -> RangeFrame:
        """Lock-step: take samples until one is stamped at or after ``stamp_s`` (at most
        ``timeout_s`` wall)."""
        import time

        t_end = time.monotonic() + timeout_s
        while True:
            self.poll()
            if self._frame.stamp_s >= stamp_s - 1e-6 or time.monotonic() >= t_end:
                return self._frame
            time.sleep(0.001)

    def missing(self) -> str | None:
        return f"PointCloud2 on {self.topic} ({self._frame.reason})" if not self.ready else None

    def close(self) -> None:
        import gc

        self.reader = self.endpoint = None
        gc.collect()
