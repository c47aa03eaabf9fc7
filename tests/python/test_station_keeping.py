"""pymavlink flies a guided setpoint stream (SET_POSITION_TARGET_LOCAL_NED, as offboard tools
send it) against `blimp serve --localization truth` in still air: once there, the
LOCAL_POSITION_NED the vehicle reports stays on the point (issue 17: the old controller
circled it at 0.2-0.7 m); and from a point away from home, RETURN_TO_LAUNCH lands the blimp
on home (the old one ended 0.3-1.0 m from it)."""

import math
import time

from gcs import mav

SETPOINT = (0.8, -0.5, -1.5)
# Position only, yaw ignored: bits for velocity, acceleration, yaw and yaw rate.
TYPE_MASK = 0b0000_1101_1111_1000


def stream(g, seconds, on_message=None, setpoint=SETPOINT):
    """Sends the setpoint and a heartbeat at 10 Hz (wall clock; 2 Hz simulated at --speed 5,
    inside the 3 s setpoint and 5 s GCS timeouts) for `seconds`, reading everything."""
    deadline = time.time() + seconds
    next_send = 0.0
    while time.time() < deadline:
        now = time.time()
        if now >= next_send:
            next_send = now + 0.1
            g.heartbeat(force=True)
            x, y, z = setpoint
            g.m.mav.set_position_target_local_ned_send(
                0, 1, 1, mav.MAV_FRAME_LOCAL_NED, TYPE_MASK, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0
            )
        msg = g.recv(0.02)
        if msg is not None and on_message is not None:
            on_message(msg)


def take_off_in_still_air(serve, tmp_path):
    """A bridge in still air, armed and 20 s (simulated) after a takeoff to 1.5 m."""
    config = tmp_path / "still.toml"
    config.write_text("[sim.wind]\nenabled = false\n")
    _, g = serve("--config", str(config))
    deadline = time.time() + 10
    while True:
        ack, _ = g.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if ack.result == mav.MAV_RESULT_ACCEPTED:
            break
        assert time.time() < deadline, f"arming refused: {g.statustexts()}"
        g.drain(0.5)
    ack, _ = g.command_long(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)
    assert ack.result == mav.MAV_RESULT_ACCEPTED, (ack, g.statustexts())
    stream_start = time.time() + 20 / 5  # 20 s simulated at --speed 5
    while time.time() < stream_start:
        g.heartbeat(force=True)
        g.recv(0.1)
    return g


def test_a_streamed_setpoint_is_held(serve, tmp_path):
    g = take_off_in_still_air(serve, tmp_path)
    # 40 s simulated to get there and settle, then 10 s measured.
    stream(g, 40 / 5)
    positions, modes = [], set()

    def record(msg):
        if msg.get_type() == "LOCAL_POSITION_NED":
            positions.append((msg.time_boot_ms, msg.x, msg.y))
        elif msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
            modes.add(msg.custom_mode >> 16 & 0xFF)

    stream(g, 10 / 5, record)
    assert modes == {6}, f"PX4 main modes {modes}, not only offboard (guided): {g.statustexts()}"
    assert len(positions) > 50, f"only {len(positions)} LOCAL_POSITION_NED in 10 s"
    span_s = (positions[-1][0] - positions[0][0]) / 1000
    assert span_s >= 9.0, f"positions cover {span_s:.1f} s"
    off = [math.hypot(x - SETPOINT[0], y - SETPOINT[1]) for _, x, y in positions]
    assert max(off) <= 0.15, f"up to {max(off):.3f} m from the setpoint (mean {sum(off) / len(off):.3f} m)"


def test_return_to_launch_lands_on_home(serve, tmp_path):
    g = take_off_in_still_air(serve, tmp_path)
    away = (1.2, 0.8, -1.5)
    stream(g, 30 / 5, setpoint=away)  # 30 s simulated to get there
    ack, _ = g.command_long(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    assert ack.result == mav.MAV_RESULT_ACCEPTED, (ack, g.statustexts())
    last = None
    deadline = time.time() + 120 / 5
    while True:
        assert time.time() < deadline, f"not landed 120 s after RTL; last position {last}: {g.statustexts()}"
        msg = g.recv(0.2)
        if msg is None:
            continue
        if msg.get_type() == "LOCAL_POSITION_NED":
            last = (msg.x, msg.y, msg.z)
        elif msg.get_type() == "EXTENDED_SYS_STATE" and msg.landed_state == mav.MAV_LANDED_STATE_ON_GROUND:
            if last is not None and -last[2] < 0.2:
                break
    off = math.hypot(last[0], last[1])
    print(f"landed {off:.3f} m from home")
    # Home is where it armed: the origin.
    assert off <= 0.25, f"landed {off:.3f} m from home at ({last[0]:.3f}, {last[1]:.3f})"
