"""MAVLink 2 message signing against pymavlink's own implementation (`setup_signing`): with
`--signing-key`, telemetry arrives signed and verifies in pymavlink, a signed ground station is
obeyed, an unsigned one can change nothing (arm, parameters, mission upload, message rates,
SETUP_SIGNING, keeping the GCS link alive), a replayed signed frame changes nothing, unsigned
loopback is an explicit opt-in, and SETUP_SIGNING over a signed link changes the key, which
persists (mode 0600) across a restart with the same state directory."""

import hashlib
import math
import os
import socket
import stat
import time

import pytest

from conftest import SPEED
from gcs import Gcs, mav

KEY = hashlib.sha256(b"blimp signing test").digest()
OTHER_KEY = hashlib.sha256(b"rotated by SETUP_SIGNING").digest()


def write_key(path, key):
    path.write_text(key.hex() + "\n")
    path.chmod(0o600)
    return path


@pytest.fixture
def key_file(tmp_path):
    return write_key(tmp_path / "signing.key", KEY)


@pytest.fixture
def ground(bridge_factory, tmp_path):
    """start(keys, *extra): a `blimp serve` sending to one pymavlink GCS per entry of
    `keys` (a key: that GCS signs with it; None: it does not sign). Returns (bridge, [Gcs])."""
    opened = []

    def start(keys, *extra, state=None, speed=SPEED):
        stations = []
        for k in keys:
            g = Gcs()
            opened.append(g)
            if k is not None:
                g.m.setup_signing(k, sign_outgoing=True)
            stations.append(g)
        links = []
        for g in stations:
            links += ["--mavlink", f"udpout:127.0.0.1:{g.port}"]
        bridge = bridge_factory("serve", "--speed", speed, *links, "--state-dir",
                                str(state or tmp_path / "state"), "-q", *extra)
        return bridge, [g.connect() for g in stations]

    yield start
    for g in opened:
        g.close()


def drain_all(stations, seconds):
    """Reads every station for `seconds`, in turns, so that no socket's backlog overflows
    (a station left unread for seconds drops the answers to its next request)."""
    deadline = time.time() + seconds
    while time.time() < deadline:
        for g in stations:
            g.recv(0.02)


def the_bridges(msgs, t):
    return [m for m in msgs if m.get_type() == t and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]


def armed(hb):
    return bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def test_telemetry_is_signed_and_a_signed_gcs_is_obeyed(ground, key_file):
    _, (g,) = ground([KEY], "--signing-key", str(key_file))
    # Let unsigned frames through (pymavlink would drop them as BAD_DATA) so that they show.
    g.m.mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: True
    msgs = g.drain(1.0)
    assert len(msgs) > 10, msgs
    assert all(m.get_signed() for m in msgs), [m.get_type() for m in msgs if not m.get_signed()]
    s = g.m.mav.signing
    assert s.goodsig_count > 10 and s.badsig_count == 0, (s.goodsig_count, s.badsig_count)
    before = g.param_read("DIST_KP").param_value
    echo = g.param_set("DIST_KP", before + 0.25)
    assert abs(echo.param_value - (before + 0.25)) < 1e-6
    assert abs(g.param_read("DIST_KP").param_value - (before + 0.25)) < 1e-6


def test_an_unsigned_gcs_changes_nothing(ground, key_file):
    _, (good, bad) = ground([KEY, None], "--signing-key", str(key_file))
    before = good.param_read("DIST_KP").param_value
    bad.drain(0.5)
    mark = bad.mark()
    bad.m.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    bad.m.mav.param_set_send(1, 1, b"DIST_KP", before + 1.0, mav.MAV_PARAM_TYPE_REAL32)
    bad.m.mav.mission_count_send(1, 1, 3, mav.MAV_MISSION_TYPE_MISSION)
    # Silence the HEARTBEAT and the position.
    for msg_id in (mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
        bad.m.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, -1, 0, 0, 0, 0, 0)
    bad.m.mav.setup_signing_send(1, 1, list(OTHER_KEY), 0)
    drain_all([good, bad], 2.0)
    later = bad.mark()
    drain_all([good, bad], 1.0)
    msgs = bad.seen[mark:]
    types = {m.get_type() for m in msgs}
    assert "COMMAND_ACK" not in types, "an unsigned COMMAND_LONG was answered"
    assert "MISSION_REQUEST_INT" not in types and "MISSION_REQUEST" not in types, "unsigned upload started"
    hbs = the_bridges(msgs, "HEARTBEAT")
    assert hbs and not any(armed(h) for h in hbs), "armed by an unsigned GCS"
    for t in ("HEARTBEAT", "LOCAL_POSITION_NED"):
        assert the_bridges(bad.seen[later:], t), f"an unsigned SET_MESSAGE_INTERVAL silenced {t}"
    # The unsigned GCS still sees everything, signed (its pymavlink has no key and ignores
    # signatures); the parameter did not change and the key did not either.
    assert all(m.get_msgbuf()[2] & 0x01 for m in msgs)
    assert abs(good.param_read("DIST_KP").param_value - before) < 1e-6, "unsigned PARAM_SET applied"
    assert good.m.mav.signing.badsig_count == 0, "the key changed"


def test_a_replayed_signed_frame_changes_nothing(ground, key_file):
    _, (g,) = ground([KEY], "--signing-key", str(key_file))
    before = g.param_read("DIST_KP").param_value
    first, second = round(before + 0.5, 3), round(before + 0.75, 3)
    # Capture the exact bytes of a signed PARAM_SET as it goes out.
    captured = g.m.mav.param_set_encode(1, 1, b"DIST_KP", first, mav.MAV_PARAM_TYPE_REAL32).pack(g.m.mav)
    assert captured[2] & 0x01, "pymavlink signed it"
    g.m.write(captured)
    assert abs(g.wait("PARAM_VALUE", cond=lambda p: p.param_id == "DIST_KP").param_value - first) < 1e-6
    assert abs(g.param_set("DIST_KP", second).param_value - second) < 1e-6
    # The same bytes again, from the GCS's own socket and from another host's socket.
    g.m.write(captured)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        (bridge_address,) = g.m.clients  # the one sender a pymavlink udpin has heard
        s.sendto(captured, bridge_address)
    g.drain(1.0)
    assert abs(g.param_read("DIST_KP").param_value - second) < 1e-6, "a replayed PARAM_SET applied"


@pytest.mark.parametrize("via", ["flag", "config"])
def test_unsigned_loopback_is_an_explicit_opt_in(ground, key_file, tmp_path, via):
    if via == "flag":
        extra = ["--signing-key", str(key_file), "--allow-unsigned-loopback"]
    else:
        config = tmp_path / "blimp.toml"
        config.write_text(f'[security]\nsigning_key_file = "{key_file}"\nallow_unsigned_loopback = true\n')
        extra = ["--config", str(config)]
    _, (g,) = ground([None], *extra)
    before = g.param_read("DIST_KP").param_value
    assert abs(g.param_set("DIST_KP", before + 0.125).param_value - (before + 0.125)) < 1e-6
    # What the bridge sends is still signed.
    assert all(m.get_msgbuf()[2] & 0x01 for m in g.drain(0.5))


def test_without_the_opt_in_an_unsigned_loopback_gcs_is_ignored(ground, key_file, tmp_path):
    config = tmp_path / "blimp.toml"
    config.write_text(f'[security]\nsigning_key_file = "{key_file}"\n')
    _, (g,) = ground([None], "--config", str(config))
    g.m.mav.param_request_read_send(1, 1, b"DIST_KP", -1)
    assert g.wait("PARAM_VALUE", timeout=2.0) is None


def test_an_unsigned_gcs_cannot_keep_the_gcs_link_alive(ground, key_file):
    _, (good, bad) = ground([KEY, None], "--signing-key", str(key_file), speed="1")
    assert abs(good.param_set("FS_GCS_TIMEOUT", 2.0).param_value - 2.0) < 1e-6
    good.drain(1.0)  # localization settles
    mark = good.mark()
    assert good.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED, good.statustexts(mark)
    nan = math.nan
    assert good.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, 1.0) == mav.MAV_RESULT_ACCEPTED, \
        good.statustexts(mark)
    # The real GCS goes silent; an unsigned one keeps sending GCS heartbeats as it.
    good.heartbeat = lambda force=False: None
    deadline = time.time() + 8.0
    lost = False
    while time.time() < deadline and not lost:
        bad.m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        drain_all([good, bad], 0.1)
        lost = any("GCS link lost" in t for t in good.statustexts(mark))
    assert lost, f"unsigned heartbeats kept the GCS link alive: {good.statustexts(mark)}"


def test_setup_signing_over_a_signed_link_changes_the_key_and_it_persists(ground, key_file, tmp_path):
    state = tmp_path / "state-signing"
    bridge, (g,) = ground([KEY], "--signing-key", str(key_file), state=state)
    mark = g.mark()
    initial = int((time.time() - 1420070400) * 100_000)
    g.m.mav.setup_signing_send(1, 1, list(OTHER_KEY), initial)
    g.m.setup_signing(OTHER_KEY, sign_outgoing=True)
    deadline = time.time() + 5
    while time.time() < deadline and not any("signing key changed" in t for t in g.statustexts(mark)):
        g.recv(0.2)
    assert any("signing key changed" in t for t in g.statustexts(mark)), g.statustexts(mark)
    before = g.param_read("DIST_KP").param_value
    assert abs(g.param_set("DIST_KP", before + 0.5).param_value - (before + 0.5)) < 1e-6
    path = state / "signing.json"
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600, oct(os.stat(path).st_mode)
    assert OTHER_KEY.hex() in path.read_text()
    g.close()
    assert bridge.stop() == 0

    # Restarted with the same state directory and the same --signing-key file: the new key.
    _, (g2, old) = ground([OTHER_KEY, None], "--signing-key", str(key_file), state=state)
    assert abs(g2.param_read("DIST_KP").param_value - (before + 0.5)) < 1e-6
    assert g2.m.mav.signing.badsig_count == 0
    # The old key is refused.
    old.m.setup_signing(KEY, sign_outgoing=True)
    old.m.mav.param_set_send(1, 1, b"DIST_KP", before + 2.0, mav.MAV_PARAM_TYPE_REAL32)
    drain_all([g2, old], 1.0)
    assert abs(g2.param_read("DIST_KP").param_value - (before + 0.5)) < 1e-6, "the old key still works"
