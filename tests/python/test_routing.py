"""Routing by target (issue 17): with two ground stations on two links, a reply addressed to one
(COMMAND_ACK, MISSION_COUNT, MISSION_ACK) goes only to the link where that station was heard;
telemetry (no target) goes to both. With different system ids, and with the same system id and
different component ids."""

import time

import pytest

from gcs import Gcs, mav


def replies_to(g, kinds, seconds):
    """The messages of `kinds` addressed to `g`'s (system, component) read for `seconds`."""
    got = []
    for m in g.drain(seconds):
        if m.get_type() in kinds:
            got.append(m)
    return got


@pytest.mark.parametrize("ids", [((255, 190), (254, 190)), ((255, 190), (255, 191))],
                         ids=["different systems", "same system, different components"])
def test_replies_go_only_where_their_target_was_heard(bridge_factory, tmp_path, ids):
    a, b = Gcs(*ids[0]), Gcs(*ids[1])
    try:
        bridge_factory("serve", "--speed", "5", "--state-dir", str(tmp_path / "state"), "-q",
                       "--mavlink", f"udpout:127.0.0.1:{a.port}", "--mavlink", f"udpout:127.0.0.1:{b.port}")
        a.connect()
        b.connect()
        # Both speak once, so the router knows where each one is.
        a.heartbeat(force=True)
        b.heartbeat(force=True)
        a.drain(0.5)
        b.drain(0.5)
        # A asks: a command and a mission download.
        a.m.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        a.m.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
        kinds = {"COMMAND_ACK", "MISSION_COUNT", "MISSION_ACK"}
        got_a = replies_to(a, kinds, 1.5)
        got_b = replies_to(b, kinds, 0.5)
        assert {m.get_type() for m in got_a} >= {"COMMAND_ACK", "MISSION_COUNT"}, got_a
        assert all((m.target_system, m.target_component) == ids[0] for m in got_a), got_a
        assert got_b == [], f"B heard A's replies: {got_b}"
        # Telemetry still reaches both.
        assert a.wait("LOCAL_POSITION_NED", timeout=2) is not None
        assert b.wait("LOCAL_POSITION_NED", timeout=2) is not None
        # And B's own replies reach B only.
        b.m.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        assert b.wait("COMMAND_ACK", timeout=3) is not None
        assert [m for m in replies_to(a, {"COMMAND_ACK"}, 0.5)] == []
    finally:
        a.close()
        b.close()
