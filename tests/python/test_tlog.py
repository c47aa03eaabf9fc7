"""`--tlog FILE` writes a telemetry log that pymavlink's mavlogdump.py reads: LOCAL_POSITION_NED
and ATTITUDE with plausible values, timestamps in microseconds since the Unix epoch, and the
messages received from the ground station as well as those sent."""

import json
import math
import pathlib
import re
import struct
import subprocess
import sys
import time

from gcs import Gcs

from conftest import SPEED

MAVLOGDUMP = pathlib.Path(sys.executable).parent / "mavlogdump.py"


def mavlogdump(*args):
    assert MAVLOGDUMP.exists(), f"{MAVLOGDUMP} missing (installed with pymavlink)"
    out = subprocess.run([sys.executable, str(MAVLOGDUMP), "--dialect", "common", *args],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_tlog_readable_by_mavlogdump(bridge_factory, tmp_path):
    tlog = tmp_path / "flight.tlog"
    g = Gcs()
    t_start = time.time()
    bridge = bridge_factory("serve", "--speed", SPEED, "--mavlink", f"udpout:127.0.0.1:{g.port}",
                            "--state-dir", str(tmp_path / "state"), "--tlog", str(tlog), "-q")
    g.connect()
    g.drain(3.0)  # a few seconds of telemetry, with our HEARTBEATs going the other way
    g.close()
    assert bridge.stop() == 0
    t_end = time.time()

    raw = tlog.read_bytes()
    assert len(raw) > 1000, f"tlog only {len(raw)} bytes"
    # The first record: 8-byte big-endian microseconds since the epoch, then a MAVLink frame.
    (usec,) = struct.unpack(">Q", raw[:8])
    assert t_start - 5 <= usec / 1e6 <= t_end + 5, f"first record stamped {usec} µs"
    assert raw[8] in (0xFD, 0xFE), f"byte 8 is 0x{raw[8]:02x}, not a MAVLink start byte"

    # Standard output format: one line per message, "<date time>: TYPE {field : value, ...}".
    text = mavlogdump("--types", "LOCAL_POSITION_NED,ATTITUDE", str(tlog))
    lines = [ln for ln in text.splitlines() if ln.strip()]
    pos_lines = [ln for ln in lines if "LOCAL_POSITION_NED {" in ln]
    att_lines = [ln for ln in lines if "ATTITUDE {" in ln]
    assert len(pos_lines) >= 20, f"{len(pos_lines)} LOCAL_POSITION_NED lines:\n{text[:2000]}"
    assert len(att_lines) >= 10, f"{len(att_lines)} ATTITUDE lines:\n{text[:2000]}"
    assert len(pos_lines) + len(att_lines) == len(lines), "--types let other messages through"
    m = re.search(r"x : (-?[\d.e+-]+), y : (-?[\d.e+-]+), z : (-?[\d.e+-]+)", pos_lines[-1])
    assert m, pos_lines[-1]

    # JSON format for the values.
    records = [json.loads(ln) for ln in mavlogdump("--format", "json", "--types", "LOCAL_POSITION_NED,ATTITUDE",
                                                   str(tlog)).splitlines() if ln.strip()]
    pos = [r for r in records if r["meta"]["type"] == "LOCAL_POSITION_NED"]
    att = [r for r in records if r["meta"]["type"] == "ATTITUDE"]
    assert pos and att
    for r in records:
        assert t_start - 5 <= r["meta"]["timestamp"] <= t_end + 5, r["meta"]
        assert all(math.isfinite(v) for v in r["data"].values() if isinstance(v, float)), r
    boot = [r["data"]["time_boot_ms"] for r in pos]
    assert boot == sorted(boot) and boot[-1] > boot[0], "time_boot_ms must increase"
    # Disarmed on the floor at the origin: near (0, 0, 0), hardly moving, level.
    for r in pos:
        d = r["data"]
        assert abs(d["x"]) < 0.5 and abs(d["y"]) < 0.5 and -0.5 < d["z"] < 0.2, d
        assert max(abs(d["vx"]), abs(d["vy"]), abs(d["vz"])) < 0.5, d
    for r in att:
        d = r["data"]
        assert abs(d["roll"]) < 0.3 and abs(d["pitch"]) < 0.3, d
        assert -math.pi - 1e-3 <= d["yaw"] <= math.pi + 1e-3, d
    # At --speed 5 the 30 Hz pose stream is ~150 messages per wall second.
    span = (records[-1]["meta"]["timestamp"] - records[0]["meta"]["timestamp"]) or 1.0
    assert len(pos) / span > 50, f"{len(pos)} LOCAL_POSITION_NED over {span:.2f} s of log"

    # Messages received are logged too: our GCS HEARTBEATs (system 255).
    hb = [json.loads(ln) for ln in mavlogdump("--format", "json", "--show-source", "--types", "HEARTBEAT",
                                                str(tlog)).splitlines()
          if ln.strip()]
    sources = {(r["meta"]["srcSystem"], r["meta"]["srcComponent"]) for r in hb}
    assert (1, 1) in sources, sources
    assert (255, 190) in sources, f"received GCS HEARTBEATs missing from the tlog: {sources}"
