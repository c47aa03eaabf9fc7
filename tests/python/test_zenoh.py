"""The Zenoh mirror seen by a real Zenoh client (eclipse-zenoh 1.10.2): the raw frames on
`mavlink_raw/out` decode with pymavlink and equal what arrived over MAVLink UDP, the status
queryable answers, and the liveliness token vanishes when the bridge stops."""

import json
import os
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

zenoh = pytest.importorskip("zenoh")

from conftest import SPEED, free_tcp_port  # noqa: E402
from gcs import udpin_any_port  # noqa: E402


def open_client(endpoint, timeout=15.0):
    """A Zenoh client session to `endpoint`, retried until the bridge listens."""
    conf = zenoh.Config.from_json5(
        json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                    "scouting": {"multicast": {"enabled": False}}}))
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(conf)
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def wait_for(pred, timeout, step=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return False


def udp_frames(conn, seconds):
    """(arrival time, frame bytes) of every MAVLink frame received for `seconds`."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = conn.recv_match(blocking=True, timeout=0.2)
        if msg is not None and msg.get_type() != "BAD_DATA":
            out.append((time.monotonic(), bytes(msg.get_msgbuf())))
    return out


@pytest.mark.timeout(90)
def test_raw_frames_status_and_liveliness(bridge_factory, tmp_path):
    conn, uport = udpin_any_port(source_system=255)
    zport = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    bridge = bridge_factory("serve", "--speed", SPEED, "-q",
                            "--mavlink", f"udpout:127.0.0.1:{uport}",
                            "--state-dir", str(tmp_path / "state"),
                            "--zenoh-listen", endpoint)
    session = open_client(endpoint)
    try:
        liveliness = []
        live_sub = session.liveliness().declare_subscriber(
            "blimp/*/online", history=True,
            handler=lambda s: liveliness.append((str(s.key_expr), s.kind)))
        raw = []
        raw_sub = session.declare_subscriber(
            "mavlink_raw/out",
            handler=lambda s: raw.append((time.monotonic(), s.payload.to_bytes(), str(s.encoding))))
        assert wait_for(lambda: ("blimp/1/online", zenoh.SampleKind.PUT) in liveliness, 10), liveliness
        time.sleep(0.5)  # declarations propagate asynchronously
        # Discard the datagrams queued in our UDP socket since the bridge started: their receive
        # time is when we read them, not when they were sent, so they would fall into the
        # comparison window below although they went out before the Zenoh subscription existed.
        while conn.recv_match(blocking=False) is not None:
            pass

        got = udp_frames(conn, 4.0)
        assert len(got) > 50, "the bridge streams telemetry over UDP"
        assert wait_for(lambda: raw and raw[-1][0] >= got[-1][0], 2)
        first_raw = raw[0][0]
        zenoh_frames = {}
        parser = mavutil.mavlink.MAVLink(None)
        for _, frame, encoding in list(raw):
            assert encoding == "application/octet-stream;mavlink"
            msgs = parser.parse_buffer(frame)
            assert msgs and len(msgs) == 1, frame.hex()
            zenoh_frames[frame] = msgs[0]
        # Every UDP frame sent while both were listening (with a margin) came over Zenoh, and
        # decodes there to the same message, field by field.
        window = [f for t, f in got if first_raw + 0.5 < t < got[-1][0] - 0.5]
        assert len(window) > 30
        names = set()
        for frame in window:
            assert frame in zenoh_frames, f"UDP frame {frame.hex()} missing on Zenoh"
            udp_msg = parser.parse_buffer(frame)[0]
            z = zenoh_frames[frame]
            assert z.get_type() == udp_msg.get_type()
            assert z.to_dict() == udp_msg.to_dict()
            assert (z.get_srcSystem(), z.get_srcComponent(), z.get_seq()) == \
                (udp_msg.get_srcSystem(), udp_msg.get_srcComponent(), udp_msg.get_seq())
            names.add(z.get_type())
        assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED"} <= names, names

        # The JSON layout of BlueOS mavlink-server.
        sample = []
        hb_sub = session.declare_subscriber("mavlink/1/1/HEARTBEAT", handler=lambda s: sample.append(s))
        assert wait_for(lambda: sample, 5)
        s = sample[0]
        assert str(s.encoding) == "application/json;mavlink"
        doc = json.loads(s.payload.to_string())
        assert doc["header"]["system_id"] == 1 and doc["header"]["component_id"] == 1
        assert doc["message"]["type"] == "HEARTBEAT"
        assert doc["message"]["mavtype"]["type"] == "MAV_TYPE_AIRSHIP"
        hb_sub.undeclare()

        # The status queryable, for observers that join late.
        replies = [r for r in session.get("blimp/1/status", timeout=5.0)]
        assert replies and replies[0].ok is not None, replies
        status = json.loads(replies[0].ok.payload.to_string())
        assert status["system_id"] == 1
        assert status["armed"] is False
        assert status["mode"]
        assert status["battery"] is not None
        assert status["localization"] is not None
        assert status["published"] > 0 and status["dropped"] == 0

        # The pose, at the pose rate.
        poses = []
        pose_sub = session.declare_subscriber("blimp/1/pose", handler=lambda s: poses.append(s))
        assert wait_for(lambda: len(poses) >= 3, 5)
        pose = json.loads(poses[-1].payload.to_string())
        for k in ("x", "y", "z", "yaw", "vx", "vy", "vz", "source", "quality", "timestamp"):
            assert k in pose, pose
        pose_sub.undeclare()

        # Stopping the bridge withdraws its liveliness token.
        bridge.stop()
        assert wait_for(lambda: ("blimp/1/online", zenoh.SampleKind.DELETE) in liveliness, 10), liveliness
        raw_sub.undeclare()
        live_sub.undeclare()
    finally:
        session.close()
        conn.close()
