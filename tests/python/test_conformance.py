"""What ground stations rely on, checked with pymavlink against `blimp serve` (issue 17):
TIMESYNC answered as PX4 does, the pre-arm bit of SYS_STATUS telling exactly when arming would
succeed, MISSION_CLEAR_ALL in flight holding in place, plans that leave the fence or the height
limit refused at upload with the item named, takeoff's own sub-mode, ArduPilot Blimp's mode
numbers beside PX4's, and stream rates that are what GET_MESSAGE_INTERVAL says."""

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from gcs import e7, item, ned_to_global, px4_mode  # noqa: E402

mav = mavutil.mavlink

HOLD = px4_mode(4, 3)
MISSION = px4_mode(4, 4)
RTL = px4_mode(4, 5)
TAKEOFF = px4_mode(4, 2)
PREARM = mav.MAV_SYS_STATUS_PREARM_CHECK
GEOFENCE = mav.MAV_SYS_STATUS_GEOFENCE


def origin_of(g):
    o = g.wait("GPS_GLOBAL_ORIGIN", timeout=10)
    assert o is not None, "no GPS_GLOBAL_ORIGIN"
    return o.latitude / 1e7, o.longitude / 1e7


def waypoint(origin, seq, north_m, east_m, alt_m, command=mav.MAV_CMD_NAV_WAYPOINT, params=(0.0, 0.25, 0.0, float("nan"))):
    lat, lon = ned_to_global(origin, north_m, east_m)
    return item(seq, command, params=params, x=e7(lat), y=e7(lon), z=alt_m)


def wait_mode(g, custom_mode, timeout=10.0):
    hb = g.wait("HEARTBEAT", timeout=timeout,
                cond=lambda h: h.get_srcComponent() == 1 and h.custom_mode == custom_mode)
    assert hb is not None, f"mode {custom_mode:#x} not reported within {timeout} s"
    return hb


def wait_height(g, above_m, timeout=20.0):
    p = g.wait("LOCAL_POSITION_NED", timeout=timeout, cond=lambda p: -p.z >= above_m)
    assert p is not None, f"never above {above_m} m"
    return p


def arm(g):
    # The pre-arm bit goes healthy once the localization and the gondola are up.
    s = g.wait("SYS_STATUS", timeout=10, cond=lambda s: s.onboard_control_sensors_health & PREARM)
    assert s is not None, "pre-arm checks never passed"
    assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED


def test_timesync_is_answered_with_our_clock_in_ns(serve):
    _, g = serve()
    g.m.mav.timesync_send(0, 123_456_789)
    ts = g.wait("TIMESYNC", timeout=3, cond=lambda t: t.ts1 == 123_456_789)
    assert ts is not None, "TIMESYNC not answered"
    assert ts.tc1 > 0
    # tc1 is the vehicle's clock in nanoseconds: the same clock as time_boot_ms (within a
    # second of it; the simulated clock runs at the --speed factor).
    att = g.wait("ATTITUDE", timeout=3)
    assert abs(ts.tc1 / 1e6 - att.time_boot_ms) < 5_000, (ts.tc1, att.time_boot_ms)
    # A TIMESYNC that is itself an answer (tc1 != 0) is not answered again.
    g.m.mav.timesync_send(42, 987_654_321)
    assert g.wait("TIMESYNC", timeout=1.5, cond=lambda t: t.ts1 == 987_654_321) is None


def test_prearm_bit_is_healthy_exactly_when_arming_succeeds(serve):
    _, g = serve()
    s = g.wait("SYS_STATUS", timeout=10, cond=lambda s: s.onboard_control_sensors_health & PREARM)
    assert s is not None, "pre-arm checks never passed in a healthy simulation"
    assert s.onboard_control_sensors_present & PREARM and s.onboard_control_sensors_enabled & PREARM
    # A critical battery threshold above the battery's charge: arming would be refused, and
    # the bit says so first.
    g.param_set("FS_BATT_CRIT", 100.0)
    s = g.wait("SYS_STATUS", timeout=5, cond=lambda s: not s.onboard_control_sensors_health & PREARM)
    assert s is not None, "pre-arm bit still healthy with the battery below the critical level"
    assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_DENIED
    g.param_set("FS_BATT_CRIT", 10.0)
    s = g.wait("SYS_STATUS", timeout=5, cond=lambda s: s.onboard_control_sensors_health & PREARM)
    assert s is not None, "pre-arm bit did not come back"
    assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED


def test_geofence_bit_is_present_and_healthy_so_mavproxy_sees_no_breach(serve):
    _, g = serve()
    s = g.wait("SYS_STATUS", timeout=10)
    assert s.onboard_control_sensors_present & GEOFENCE
    assert s.onboard_control_sensors_enabled & GEOFENCE
    assert s.onboard_control_sensors_health & GEOFENCE


def test_mission_clear_all_in_flight_holds_in_place(serve):
    _, g = serve()
    origin = origin_of(g)
    items = [waypoint(origin, 0, 1.5, 0.0, 1.5), waypoint(origin, 1, 1.5, 1.5, 1.5),
             waypoint(origin, 2, -1.5, 1.5, 1.5)]
    ack, _ = g.upload(items)
    assert ack.type == mav.MAV_MISSION_ACCEPTED
    arm(g)
    assert g.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_ACCEPTED
    wait_height(g, 1.3, timeout=30)
    g.m.mav.mission_clear_all_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
    ack = g.wait("MISSION_ACK", timeout=3)
    assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED
    wait_mode(g, HOLD, timeout=3)
    at_clear = g.wait("LOCAL_POSITION_NED", timeout=2)
    # Held for 10 simulated seconds (2 s at --speed 5): still armed, still in the air, near
    # where it was.
    seen = g.drain(2.0)
    pos = [m for m in seen if m.get_type() == "LOCAL_POSITION_NED"]
    hbs = [m for m in seen if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert pos and hbs
    assert all(h.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED for h in hbs), "disarmed after CLEAR_ALL"
    assert all(h.custom_mode == HOLD for h in hbs)
    heights = [-p.z for p in pos]
    assert min(heights) > 1.2, f"descended after MISSION_CLEAR_ALL: {min(heights):.2f} m"
    drift = max(((p.x - at_clear.x) ** 2 + (p.y - at_clear.y) ** 2) ** 0.5 for p in pos)
    assert drift < 0.6, f"wandered {drift:.2f} m from where the mission was cleared"


def _upload_refused(g, items, want_in_text):
    mark = g.mark()
    ack, _ = g.upload(items)
    assert ack.type != mav.MAV_MISSION_ACCEPTED, "an infeasible mission was accepted"
    g.drain(0.5)
    texts = g.statustexts(mark)
    assert any(want_in_text in t for t in texts), texts
    return ack


def test_missions_outside_the_fence_or_above_the_limit_are_refused_naming_the_item(serve):
    _, g = serve()
    origin = origin_of(g)
    # An inclusion fence: a 3 m x 3 m square around the origin.
    corners = [(1.5, 1.5), (1.5, -1.5), (-1.5, -1.5), (-1.5, 1.5)]
    fence = []
    for i, (n, e) in enumerate(corners):
        lat, lon = ned_to_global(origin, n, e)
        fence.append(item(i, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, frame=mav.MAV_FRAME_GLOBAL,
                          params=(4.0, 0.0, 0.0, 0.0), x=e7(lat), y=e7(lon), z=0.0, current=0,
                          mission_type=mav.MAV_MISSION_TYPE_FENCE))
    ack, _ = g.upload(fence, mission_type=mav.MAV_MISSION_TYPE_FENCE)
    assert ack.type == mav.MAV_MISSION_ACCEPTED
    ok = [waypoint(origin, 0, 1.0, 0.0, 1.5), waypoint(origin, 1, 0.0, 1.0, 1.5)]
    assert g.upload(ok)[0].type == mav.MAV_MISSION_ACCEPTED
    # Item 1 is 1.5 m outside the fence.
    out = [waypoint(origin, 0, 1.0, 0.0, 1.5), waypoint(origin, 1, 3.0, 0.0, 1.5)]
    _upload_refused(g, out, "item 1")
    # Item 2 above GF_MAX_HGT (2.5 m).
    high = [waypoint(origin, 0, 1.0, 0.0, 1.5), waypoint(origin, 1, 0.0, 1.0, 1.5),
            waypoint(origin, 2, 0.0, 0.0, 2.8)]
    _upload_refused(g, high, "item 2")
    # The stored mission is still the feasible one.
    count, got = g.download()
    assert count.count == 2
    # An exclusion zone (a 1 m square at 1 m north) and a mission that enters it.
    excl = []
    for i, (n, e) in enumerate([(1.5, 0.5), (1.5, -0.5), (0.5, -0.5), (0.5, 0.5)]):
        lat, lon = ned_to_global(origin, n, e)
        excl.append(item(i, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, frame=mav.MAV_FRAME_GLOBAL,
                         params=(4.0, 0.0, 0.0, 0.0), x=e7(lat), y=e7(lon), z=0.0, current=0,
                         mission_type=mav.MAV_MISSION_TYPE_FENCE))
    assert g.upload(excl, mission_type=mav.MAV_MISSION_TYPE_FENCE)[0].type == mav.MAV_MISSION_ACCEPTED
    into = [waypoint(origin, 0, 0.0, 1.0, 1.5), waypoint(origin, 1, 1.0, 0.0, 1.5)]
    _upload_refused(g, into, "item 1")


def test_takeoff_reports_its_own_sub_mode_then_holds(serve):
    _, g = serve()
    arm(g)
    assert g.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), 1.2) \
        == mav.MAV_RESULT_ACCEPTED
    wait_mode(g, TAKEOFF, timeout=2)
    ext = g.wait("EXTENDED_SYS_STATE", timeout=3)
    assert ext.landed_state == mav.MAV_LANDED_STATE_TAKEOFF
    wait_mode(g, HOLD, timeout=20)
    p = g.wait("LOCAL_POSITION_NED", timeout=2)
    assert abs(-p.z - 1.2) < 0.2, f"held at {-p.z:.2f} m after a takeoff to 1.2 m"
    # PX4's layout: DO_SET_MODE(AUTO, TAKEOFF) is a takeoff too.
    assert g.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 2) == mav.MAV_RESULT_ACCEPTED
    # Standard modes: MAV_CMD_DO_SET_STANDARD_MODE(POSITION_HOLD).
    assert g.command(mav.MAV_CMD_DO_SET_STANDARD_MODE, mav.MAV_STANDARD_MODE_POSITION_HOLD) == mav.MAV_RESULT_ACCEPTED
    wait_mode(g, HOLD, timeout=3)
    cm = g.wait("CURRENT_MODE", timeout=3, cond=lambda c: c.custom_mode == HOLD)
    assert cm.standard_mode == mav.MAV_STANDARD_MODE_POSITION_HOLD


def test_ardupilot_blimp_mode_numbers_are_understood(serve):
    """pymavlink and MAVProxy send ArduPilot Blimp's numbers to a MAV_TYPE_AIRSHIP that is not
    PX4: DO_SET_MODE(1, number) from set_mode_apm, and the legacy SET_MODE message."""
    _, g = serve()
    origin = origin_of(g)
    assert g.upload([waypoint(origin, 0, 1.0, 0.0, 1.2), waypoint(origin, 1, 1.0, 1.0, 1.2)])[0].type \
        == mav.MAV_MISSION_ACCEPTED
    arm(g)
    blimp = mavutil.mode_mapping_byname(mav.MAV_TYPE_AIRSHIP)
    assert blimp["AUTO"] == 5 and blimp["RTL"] == 4 and blimp["LOITER"] == 3
    assert g.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, blimp["AUTO"]) \
        == mav.MAV_RESULT_ACCEPTED
    wait_mode(g, MISSION, timeout=3)
    wait_height(g, 0.8, timeout=20)
    # The legacy SET_MODE message with Blimp's LOITER, answered with DO_SET_MODE's ACK.
    g.m.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, blimp["LOITER"])
    ack = g.wait("COMMAND_ACK", timeout=3, cond=lambda a: a.command == mav.MAV_CMD_DO_SET_MODE)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    wait_mode(g, HOLD, timeout=3)
    # SET_MODE with a PX4 word still works.
    g.m.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MISSION)
    ack = g.wait("COMMAND_ACK", timeout=3, cond=lambda a: a.command == mav.MAV_CMD_DO_SET_MODE)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    wait_mode(g, MISSION, timeout=3)
    assert g.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, blimp["RTL"]) \
        == mav.MAV_RESULT_ACCEPTED
    wait_mode(g, RTL, timeout=3)
    # VELOCITY has no counterpart here.
    assert g.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, blimp["VELOCITY"]) \
        == mav.MAV_RESULT_UNSUPPORTED


def _interval_us(g, msg_id):
    ack = g.command(mav.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id)
    assert ack == mav.MAV_RESULT_ACCEPTED
    mi = g.wait("MESSAGE_INTERVAL", timeout=3, cond=lambda m: m.message_id == msg_id)
    assert mi is not None
    return mi.interval_us


def _rate_hz(g, name, sim_seconds):
    """Messages per simulated second, counted on their time_boot_ms."""
    stamps = []
    first = g.wait(name, timeout=3)
    t0 = first.time_boot_ms + 200  # past the change
    while True:
        m = g.wait(name, timeout=3)
        assert m is not None, f"{name} stopped"
        if m.time_boot_ms >= t0 + sim_seconds * 1000:
            break
        if m.time_boot_ms >= t0:
            stamps.append(m.time_boot_ms)
    return len(stamps) / sim_seconds


def test_stream_rates_are_what_get_message_interval_says(serve):
    _, g = serve(speed="2")
    att, pos = mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    # ATTITUDE at the gondola IMU's rate, 50 Hz.
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, att, 20_000) == mav.MAV_RESULT_ACCEPTED
    assert _interval_us(g, att) == 20_000
    rate = _rate_hz(g, "ATTITUDE", 6)
    assert abs(rate - 50.0) <= 2.5, f"ATTITUDE at {rate:.1f} Hz, 50 granted"
    # Faster than the IMU: granted at the IMU's rate, and GET says so.
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, att, 5_000) == mav.MAV_RESULT_ACCEPTED
    assert _interval_us(g, att) == 20_000
    # A rate between: 40 Hz from 50 Hz samples.
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, att, 25_000) == mav.MAV_RESULT_ACCEPTED
    rate = _rate_hz(g, "ATTITUDE", 6)
    assert abs(rate - 40.0) <= 2.0, f"ATTITUDE at {rate:.1f} Hz, 40 granted"
    # Position at the control rate: 50 Hz asked, 30 Hz granted and said.
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, pos, 20_000) == mav.MAV_RESULT_ACCEPTED
    assert abs(_interval_us(g, pos) - 33_333) <= 1
    rate = _rate_hz(g, "LOCAL_POSITION_NED", 6)
    assert abs(rate - 30.0) <= 1.5, f"LOCAL_POSITION_NED at {rate:.1f} Hz, 30 granted"
    # 10 Hz of position is 10 Hz.
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, pos, 100_000) == mav.MAV_RESULT_ACCEPTED
    assert _interval_us(g, pos) == 100_000
    rate = _rate_hz(g, "LOCAL_POSITION_NED", 6)
    assert abs(rate - 10.0) <= 0.5, f"LOCAL_POSITION_NED at {rate:.1f} Hz, 10 granted"
