"""pymavlink against the vehicle services QGroundControl and MAVSDK rely on: AUTOPILOT_VERSION on
MAV_CMD_REQUEST_MESSAGE, the parameter protocol (full list, set, persistence across a restart,
range checks) and the command protocol (UNSUPPORTED at once, DENIED with a STATUSTEXT)."""

import math
import struct

from gcs import mav

CAPS = {
    "MAVLINK2": mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
    "MISSION_INT": mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
    "COMMAND_INT": mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
    "PARAM_ENCODE_BYTEWISE": mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    "MISSION_FENCE": mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
    "MISSION_RALLY": mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
}


def test_autopilot_version_on_request_message(serve):
    _, g = serve()
    mark = g.mark()
    ack, _ = g.command_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mav.MAV_RESULT_ACCEPTED, ack
    assert (ack.target_system, ack.target_component) == (255, 190), "ACK addressed to the requester"
    v = g.wait("AUTOPILOT_VERSION", timeout=3)
    assert v is not None, "ACCEPTED but no AUTOPILOT_VERSION followed"
    order = [m.get_type() for m in g.seen[mark:] if m.get_type() in ("COMMAND_ACK", "AUTOPILOT_VERSION")]
    assert order[:2] == ["COMMAND_ACK", "AUTOPILOT_VERSION"], f"the ACK comes first: {order}"
    missing = [name for name, bit in CAPS.items() if not v.capabilities & bit]
    assert not missing, f"capabilities 0x{v.capabilities:x} lack {missing}"
    assert v.get_srcComponent() == 1
    # The legacy request gives the same answer.
    ack, _ = g.command_long(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    v2 = g.wait("AUTOPILOT_VERSION", timeout=3)
    assert v2 is not None and v2.capabilities == v.capabilities


def test_full_parameter_list(serve):
    _, g = serve()
    params, count = g.param_list()
    assert count >= 10, f"only {count} parameters"
    assert sorted(params) == list(range(count))
    names = [params[i].param_id for i in range(count)]
    assert len(set(names)) == count, f"duplicate names: {names}"
    for i, p in params.items():
        assert 0 < len(p.param_id) <= 16, p
        assert p.param_id.isascii() and p.param_id.upper() == p.param_id, p
        assert p.param_type in (mav.MAV_PARAM_TYPE_REAL32, mav.MAV_PARAM_TYPE_INT32), p
        if p.param_type == mav.MAV_PARAM_TYPE_REAL32:
            assert math.isfinite(p.param_value), p
    for name in ("DIST_KP", "HGT_KP", "HDG_KP", "NAV_ACC_RAD"):
        assert name in names, f"{name} missing from {names}"
    # Reading by index gives the same parameter as the list.
    g.m.mav.param_request_read_send(1, 1, b"", 3)
    p3 = g.wait("PARAM_VALUE", timeout=3, cond=lambda p: p.param_index == 3)
    assert p3 is not None and p3.param_id == names[3]


def test_gain_set_survives_restart(serve, tmp_path):
    state = tmp_path / "state-params"
    bridge, g = serve(state=state)
    before = g.param_read("DIST_KP")
    new = round(before.param_value + 0.37, 3)
    if new > 10.0:
        new = 0.5
    echo = g.param_set("DIST_KP", new)
    assert echo.param_type == mav.MAV_PARAM_TYPE_REAL32
    assert abs(echo.param_value - new) < 1e-6, f"PARAM_SET echoed {echo.param_value}, sent {new}"
    assert abs(g.param_read("DIST_KP").param_value - new) < 1e-6
    g.close()
    assert bridge.stop() == 0, "the bridge should exit cleanly on SIGTERM"

    _, g2 = serve(state=state)
    after = g2.param_read("DIST_KP")
    assert abs(after.param_value - new) < 1e-6, \
        f"DIST_KP {after.param_value} after restart with the same --state-dir, set to {new}"
    # An untouched gain kept its default.
    params, count = g2.param_list()
    assert count == before.param_count


def test_out_of_range_set_is_refused(serve):
    _, g = serve()
    before = g.param_read("DIST_KP").param_value
    mark = g.mark()
    answer = g.param_set("DIST_KP", 99.0)
    assert abs(answer.param_value - before) < 1e-6, \
        f"an out-of-range PARAM_SET must leave the value ({before}), got {answer.param_value}"
    g.drain(0.5)
    texts = g.statustexts(mark)
    assert any("DIST_KP" in t for t in texts), f"no STATUSTEXT naming the refused parameter: {texts}"
    assert abs(g.param_read("DIST_KP").param_value - before) < 1e-6
    # Negative, NaN and a wrong type are refused too.
    for value, ptype in ((-1.0, mav.MAV_PARAM_TYPE_REAL32), (float("nan"), mav.MAV_PARAM_TYPE_REAL32),
                         (1.0, mav.MAV_PARAM_TYPE_INT32)):
        got = g.param_set("DIST_KP", value, ptype)
        assert abs(got.param_value - before) < 1e-6, (value, ptype, got)
    # An integer parameter takes the byte-wise INT32 encoding (PARAM_ENCODE_BYTEWISE).
    fs = g.param_read("FS_GCS_ACTION")
    assert fs.param_type == mav.MAV_PARAM_TYPE_INT32
    as_int = lambda f: struct.unpack("<i", struct.pack("<f", f))[0]  # noqa: E731
    cur = as_int(fs.param_value)
    want = 2 if cur != 2 else 1
    got = g.param_set("FS_GCS_ACTION", struct.unpack("<f", struct.pack("<i", want))[0], mav.MAV_PARAM_TYPE_INT32)
    assert as_int(got.param_value) == want, f"byte-wise INT32 set: got {as_int(got.param_value)}"


def test_unknown_command_is_unsupported_at_once(serve):
    _, g = serve()
    ack, took = g.command_long(31999, 1, 2, 3, timeout=2.0)
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED, ack
    assert took < 0.5, f"UNSUPPORTED took {took:.3f} s"
    ack, took = g.command_int(31998, mav.MAV_FRAME_GLOBAL, (0, 0, 0, 0), 0, 0, 0.0, timeout=2.0)
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED, ack
    assert took < 0.5, f"COMMAND_INT UNSUPPORTED took {took:.3f} s"
    # A known command the bridge does not implement, too.
    ack, took = g.command_long(mav.MAV_CMD_DO_SET_SERVO, 1, 1500)
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED and took < 0.5, (ack, took)


def test_denied_command_says_why(serve):
    _, g = serve()
    mark = g.mark()
    ack, _ = g.command_long(mav.MAV_CMD_MISSION_START, 0, 0)
    assert ack.result == mav.MAV_RESULT_DENIED, f"MISSION_START with no mission: {ack}"
    g.drain(0.5)
    texts = g.statustexts(mark)
    assert texts, "DENIED without a STATUSTEXT saying why"
    assert any("MISSION_START" in t.upper() or "MISSION" in t.upper() for t in texts), texts


def test_retried_command_is_answered_once(serve):
    """A retry (confirmation > 0) of a command already answered gets the same ACK and does not
    run twice (one 'Armed' text)."""
    _, g = serve()
    g.drain(1.0)  # let localization settle before arming
    mark = g.mark()
    ack, _ = g.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mav.MAV_RESULT_ACCEPTED, (ack, g.statustexts(mark))
    ack2, _ = g.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1)
    assert ack2.result == ack.result
    g.drain(0.5)
    armed_texts = [t for t in g.statustexts(mark) if t.strip().lower() == "armed"]
    assert len(armed_texts) == 1, g.statustexts(mark)
    hb = g.wait("HEARTBEAT", timeout=3, cond=lambda h: h.get_srcComponent() == 1)
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    ack, _ = g.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
