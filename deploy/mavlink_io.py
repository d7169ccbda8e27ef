"""MAVLink 2 plumbing shared by the runtime and the mock autopilot: connections, signing, draining.

``MAVLINK20`` is set before pymavlink is imported so that extension fields (the
DISTANCE_SENSOR quaternion) and signing are available.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import select  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

# MAVLink constants used across deploy/ and hil/, by name from pymavlink's common dialect
_m = mavlink
MAV_FRAME_LOCAL_NED = _m.MAV_FRAME_LOCAL_NED
MAV_FRAME_LOCAL_FRD = _m.MAV_FRAME_LOCAL_FRD
MASK_POS_IGNORE = (
    _m.POSITION_TARGET_TYPEMASK_X_IGNORE
    | _m.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | _m.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
MASK_VEL_IGNORE = (
    _m.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | _m.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | _m.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
MASK_ACC_IGNORE = (
    _m.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | _m.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | _m.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
MASK_YAW_IGNORE = _m.POSITION_TARGET_TYPEMASK_YAW_IGNORE
MASK_YAW_RATE_IGNORE = _m.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
# velocity + yaw (2503; MAVSDK's Offboard velocity setpoint), position + yaw (2552)
TYPE_MASK_VEL_YAW = MASK_POS_IGNORE | MASK_ACC_IGNORE | MASK_YAW_RATE_IGNORE
TYPE_MASK_POS_YAW = MASK_VEL_IGNORE | MASK_ACC_IGNORE | MASK_YAW_RATE_IGNORE
MAV_SENSOR_ROTATION_CUSTOM = _m.MAV_SENSOR_ROTATION_CUSTOM
MAV_AUTOPILOT_PX4 = _m.MAV_AUTOPILOT_PX4
MAV_AUTOPILOT_ARDUPILOTMEGA = _m.MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_AUTOPILOT_INVALID = _m.MAV_AUTOPILOT_INVALID
MAV_TYPE_QUADROTOR = _m.MAV_TYPE_QUADROTOR
MAV_TYPE_ONBOARD_CONTROLLER = _m.MAV_TYPE_ONBOARD_CONTROLLER
MAV_STATE_STANDBY = _m.MAV_STATE_STANDBY
MAV_STATE_ACTIVE = _m.MAV_STATE_ACTIVE
MAV_COMP_ID_AUTOPILOT1 = _m.MAV_COMP_ID_AUTOPILOT1
MAV_COMP_ID_ONBOARD_COMPUTER = _m.MAV_COMP_ID_ONBOARD_COMPUTER
MAV_MODE_FLAG_SAFETY_ARMED = _m.MAV_MODE_FLAG_SAFETY_ARMED
MAV_MODE_FLAG_GUIDED_ENABLED = _m.MAV_MODE_FLAG_GUIDED_ENABLED
MAV_MODE_FLAG_STABILIZE_ENABLED = _m.MAV_MODE_FLAG_STABILIZE_ENABLED
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = _m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_CMD_COMPONENT_ARM_DISARM = _m.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_DO_SET_MODE = _m.MAV_CMD_DO_SET_MODE
MAV_CMD_NAV_TAKEOFF = _m.MAV_CMD_NAV_TAKEOFF
MAV_CMD_NAV_LAND = _m.MAV_CMD_NAV_LAND
MAV_CMD_REQUEST_MESSAGE = _m.MAV_CMD_REQUEST_MESSAGE
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = _m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
MAV_CMD_SET_MESSAGE_INTERVAL = _m.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_RESULT_ACCEPTED = _m.MAV_RESULT_ACCEPTED
MAV_RESULT_TEMPORARILY_REJECTED = _m.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_DENIED = _m.MAV_RESULT_DENIED
MAV_RESULT_UNSUPPORTED = _m.MAV_RESULT_UNSUPPORTED
MAV_RESULT_FAILED = _m.MAV_RESULT_FAILED
MAV_LANDED_STATE_ON_GROUND = _m.MAV_LANDED_STATE_ON_GROUND
MAV_LANDED_STATE_IN_AIR = _m.MAV_LANDED_STATE_IN_AIR
MSG_ID_HEARTBEAT = _m.MAVLINK_MSG_ID_HEARTBEAT
MSG_ID_SYS_STATUS = _m.MAVLINK_MSG_ID_SYS_STATUS
MSG_ID_ATTITUDE = _m.MAVLINK_MSG_ID_ATTITUDE
MSG_ID_LOCAL_POSITION_NED = _m.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_ID_AUTOPILOT_VERSION = _m.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_ID_HOME_POSITION = _m.MAVLINK_MSG_ID_HOME_POSITION
MSG_ID_EXTENDED_SYS_STATE = _m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
# the MAV_PROTOCOL_CAPABILITY bits the mock autopilot advertises in AUTOPILOT_VERSION
PROTOCOL_CAPABILITIES = (
    _m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | _m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | _m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | _m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

# PX4 custom_mode = (main << 16) | (sub << 24) (px4_custom_mode.h; not in common.xml)
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_TAKEOFF = 2
PX4_SUB_LOITER = 3
PX4_SUB_LAND = 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4_OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)  # 393216
PX4_HOLD = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)
PX4_LAND = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LAND)
PX4_TAKEOFF = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_TAKEOFF)
PX4_POSCTL = px4_custom_mode(PX4_MAIN_POSCTL)
# ArduCopter custom_mode = its flight mode number (ArduCopter/mode.h; not in common.xml)
AP_COPTER_STABILIZE = 0
AP_COPTER_GUIDED = 4
AP_COPTER_LOITER = 5
AP_COPTER_LAND = 9
AP_COPTER_BRAKE = 17


def load_signing_key(path: str | os.PathLike) -> bytes:
    """A 32-byte MAVLink 2 signing key from ``path``: 32 raw bytes or 64 hex digits (text)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"signing key file {p} does not exist")
    data = p.read_bytes()
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32:
        return data
    raise ValueError(
        f"signing key file {p} must hold 32 raw bytes or 64 hex digits, got {len(data)} bytes"
    )


# PX4's companion link (TELEM2, SER_TEL2_BAUD) defaults to 921600 baud; ArduPilot's SERIALn_BAUD
# must be set to match (its TELEM2 default, 57600, is too slow for 25 rays at 10 Hz: serial_budget).
DEFAULT_SERIAL_BAUD = 921600


def parse_serial(url: str) -> tuple[str, int] | None:
    """``/dev/ttyAMA0``, ``/dev/ttyAMA0,921600`` or ``serial:/dev/ttyAMA0:921600`` -> (device,
    baud).

    None for any other (network) URL. The baud defaults to :data:`DEFAULT_SERIAL_BAUD`.
    """
    if url.startswith("serial:"):
        dev, sep, baud = url[len("serial:") :].rpartition(":")
        if not sep or not baud.isdigit():  # serial:/dev/x without a baud
            dev, baud = url[len("serial:") :], ""
    elif url.startswith("/dev/"):
        dev, _, baud = url.partition(",")
    else:
        return None
    if not dev.startswith("/"):
        raise ValueError(f"connection {url!r}: serial device must be a path such as /dev/ttyAMA0")
    if not baud:
        return dev, DEFAULT_SERIAL_BAUD
    if not baud.isdigit() or int(baud) <= 0:
        raise ValueError(f"connection {url!r}: baud rate must be a positive integer, got {baud!r}")
    return dev, int(baud)


def frame_bytes(msg: mavlink.MAVLink_message, signed: bool = False) -> int:
    """Bytes one MAVLink 2 frame of ``msg`` takes on the wire (zero-truncated payload)."""
    m = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return len(msg.pack(m)) + (13 if signed else 0)


def serial_budget(n_rays: int, rate_hz: float, signed: bool = False) -> float:
    """Bytes/s the runtime needs from the autopilot: ``n_rays`` DISTANCE_SENSOR at ``rate_hz``,
    ATTITUDE and LOCAL_POSITION_NED at twice that (what the runtime asks for), HEARTBEAT at 1 Hz
    (a real autopilot streams more)."""
    q = [1.0, 0.0, 0.0, 0.0]
    ds = mavlink.MAVLink_distance_sensor_message(0, 20, 1000, 537, 0, 0, 100, 0, 0.0, 0.0, q, 100)
    att = mavlink.MAVLink_attitude_message(1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1)
    lpn = mavlink.MAVLink_local_position_ned_message(1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 129, 393216, 4, 3)
    per_period = n_rays * frame_bytes(ds, signed) + 2 * (
        frame_bytes(att, signed) + frame_bytes(lpn, signed)
    )
    return rate_hz * per_period + frame_bytes(hb, signed)


def connect(
    url: str,
    *,
    source_system: int,
    source_component: int,
    signing_key: bytes | None = None,
) -> mavutil.mavfile:
    """Open a MAVLink 2 link from a pymavlink URL (``udpin:0.0.0.0:14540``, ``udpout:host:port``)
    or a serial port (``/dev/ttyAMA0,921600``, ``serial:/dev/ttyUSB0:921600``;
    :func:`parse_serial`).

    With ``signing_key`` outgoing messages are signed and unsigned incoming ones are
    rejected (pymavlink turns them into BAD_DATA, which every reader here ignores).
    """
    serial = parse_serial(url)
    if serial is None and ":" not in url:
        raise ValueError(
            f"connection {url!r} is not a pymavlink URL such as udpin:0.0.0.0:14540 "
            "or a serial port such as /dev/ttyAMA0,921600"
        )
    try:
        if serial is not None:
            mavutil.set_dialect("common")
            conn = mavutil.mavserial(
                serial[0],
                baud=serial[1],
                source_system=source_system,
                source_component=source_component,
            )
        else:
            conn = mavutil.mavlink_connection(
                url,
                source_system=source_system,
                source_component=source_component,
                dialect="common",
            )
    except ImportError as e:
        raise ValueError(f"connection {url!r}: a serial port needs pyserial ({e})") from None
    except OSError as e:
        raise ValueError(f"cannot open connection {url!r}: {e}") from None
    conn.mav.robust_parsing = True
    if signing_key is not None:
        conn.setup_signing(
            signing_key, sign_outgoing=True, allow_unsigned_callback=lambda *_: False
        )
    return conn


def drain(conn: mavutil.mavfile, limit: int = 10000) -> Iterator[mavlink.MAVLink_message]:
    """Yield every message already received on ``conn`` without blocking (BAD_DATA skipped).

    Reads with the link's own ``recv`` (which keeps a UDP server's client address) and parses
    each read with pymavlink's ``parse_buffer`` (CRC, signing, decoding), but skips
    ``mavutil``'s ``recv_msg`` bookkeeping (``post_message``: per-system message copies, loss
    counts, parameter and mode tracking), which nothing here reads and which costs about as
    much as decoding (docs/DEPLOY.md, "bench deploy").
    """
    mav = conn.mav
    for _ in range(limit):
        try:
            data = conn.recv()
        except OSError:
            continue
        if data and conn.first_byte:
            conn.auto_mavlink_version(data)
        try:
            # an empty read still parses what an earlier read left in the buffer
            msgs = mav.parse_buffer(data or b"")
        except mavlink.MAVError:
            msgs = None
        for msg in msgs or ():
            if msg.get_type() != "BAD_DATA":
                yield msg
        if not data and not msgs:
            return


def wait_readable(conns: list, timeout_s: float) -> None:
    """Block until one of the links has data or ``timeout_s`` passes (UDP/TCP sockets only)."""
    socks = [getattr(c, "port", None) for c in conns]
    socks = [s for s in socks if hasattr(s, "fileno")]
    if timeout_s <= 0:
        return
    if not socks:
        import time

        time.sleep(timeout_s)
        return
    try:
        select.select(socks, [], [], timeout_s)
    except (OSError, ValueError):
        pass


Handler = Callable[[mavlink.MAVLink_message], None]
