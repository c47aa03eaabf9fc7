"""pymavlink flies the simulated blimp: upload a 4-item square the way QGroundControl does
(MISSION_ITEM_INT, frame 3 with degE7), arm, MISSION_START, and see every
MISSION_ITEM_REACHED and LOCAL_POSITION_NED at >= 25 Hz."""

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from gcs import udpin_any_port  # noqa: E402

EARTH_RADIUS_M = 6378137.0


def ned_to_global(origin, north_m, east_m):
    lat0, lon0 = origin
    lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon


def connect(m):
    """Waits for the bridge's HEARTBEAT on the listening connection `m` and targets it."""
    hb = m.wait_heartbeat(timeout=10)
    assert hb is not None, "no heartbeat from the bridge"
    assert hb.type == mavutil.mavlink.MAV_TYPE_AIRSHIP
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    m.target_system, m.target_component = 1, 1
    return m


def command(m, cmd, *params, timeout=3.0):
    p = list(params) + [0.0] * (7 - len(params))
    m.mav.command_long_send(m.target_system, m.target_component, cmd, 0, *p)
    deadline = time.time() + timeout
    while time.time() < deadline:
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if ack is not None and ack.command == cmd:
            return ack.result
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def upload(m, items):
    m.mav.mission_count_send(m.target_system, m.target_component, len(items), mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
    deadline = time.time() + 10
    while time.time() < deadline:
        r = m.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True, timeout=1)
        if r is None:
            continue
        if r.get_type() == "MISSION_ACK":
            return r.type
        lat, lon, alt = items[r.seq]
        m.mav.mission_item_int_send(
            m.target_system, m.target_component, r.seq,
            mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,  # QGC's frame 3, x/y still degE7
            mavutil.mavlink.MAV_CMD_NAV_WAYPOINT, int(r.seq == 0), 1,
            0, 0.25, 0, float("nan"), int(round(lat * 1e7)), int(round(lon * 1e7)), alt,
            mavutil.mavlink.MAV_MISSION_TYPE_MISSION,
        )
    raise AssertionError("upload did not finish")


def test_square_mission_over_udp(bridge_factory, tmp_path):
    m, port = udpin_any_port(source_system=255, source_component=190)
    bridge_factory("serve", "--speed", "5", "--mavlink", f"udpout:127.0.0.1:{port}", "--state-dir", str(tmp_path / "state"), "-q")
    m = connect(m)

    origin_msg = m.recv_match(type="GPS_GLOBAL_ORIGIN", blocking=True, timeout=10)
    assert origin_msg is not None, "GPS_GLOBAL_ORIGIN not sent"
    origin = (origin_msg.latitude / 1e7, origin_msg.longitude / 1e7)

    corners = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
    items = [(*ned_to_global(origin, n, e), 1.8) for n, e in corners]
    assert upload(m, items) == mavutil.mavlink.MAV_MISSION_ACCEPTED

    assert command(m, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavutil.mavlink.MAV_RESULT_ACCEPTED
    assert command(m, mavutil.mavlink.MAV_CMD_MISSION_START) == mavutil.mavlink.MAV_RESULT_ACCEPTED

    reached = []
    pose_wall = []
    pose_boot_ms = []
    deadline = time.time() + 60
    while time.time() < deadline and len(reached) < 4:
        msg = m.recv_match(type=["MISSION_ITEM_REACHED", "LOCAL_POSITION_NED"], blocking=True, timeout=1)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ITEM_REACHED":
            if not reached or reached[-1] != msg.seq:
                reached.append(msg.seq)
        else:
            pose_wall.append(time.time())
            pose_boot_ms.append(msg.time_boot_ms)
    assert reached == [0, 1, 2, 3], reached

    # Rate in vehicle time (time_boot_ms) and on the wall clock (at --speed 5 the wall rate is
    # five times the vehicle rate).
    span_s = (pose_boot_ms[-1] - pose_boot_ms[0]) / 1000.0
    vehicle_rate = (len(pose_boot_ms) - 1) / span_s
    wall_rate = (len(pose_wall) - 1) / (pose_wall[-1] - pose_wall[0])
    assert vehicle_rate >= 25.0, f"LOCAL_POSITION_NED at {vehicle_rate:.1f} Hz of vehicle time"
    assert wall_rate >= 25.0, f"LOCAL_POSITION_NED at {wall_rate:.1f} Hz wall clock"
