"""`blimp record` end to end: a replayed image folder as the camera, pymavlink sending
ATT_POS_MOCAP as the motion-capture system; the frames are paired with the interpolated truth."""

import math
import os
import pathlib
import struct
import subprocess
import threading
import time
import tomllib
import zlib

from pymavlink import mavutil

from conftest import blimp_bin

os.environ.setdefault("MAVLINK20", "1")

FRAMES = 60  # 2 s at 30 Hz
SIZE = 32


def write_png(path: pathlib.Path, rgb: tuple) -> None:
    """A SIZE x SIZE PNG of one colour with a gradient, without any imaging library."""
    rows = b"".join(b"\x00" + bytes(c for x in range(SIZE) for c in (rgb[0], (x * 8) % 256, rgb[2])) for _ in range(SIZE))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", SIZE, SIZE, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def truth_at(t: float, t0: float):
    """The motion-capture trajectory: x, y linear in time, yaw turning at 1 rad/s."""
    s = t - t0
    yaw = math.atan2(math.sin(1.0 * s), math.cos(1.0 * s))
    return 0.2 * s - 0.5, -0.1 * s + 0.3, -1.5, yaw


def test_record_pairs_frames_with_interpolated_mocap(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(FRAMES):
        write_png(frames / f"frame{i:03}.png", (i * 4 % 256, 0, 255 - i * 4 % 256))
    out = tmp_path / "dataset"
    proc = subprocess.Popen(
        [str(blimp_bin()), "record", "--camera", f"dir:{frames}", "--truth", "udpin:127.0.0.1:0", "--out", str(out), "--format", "png", "--rate", "30", "--tolerance", "0.05", "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        first = proc.stdout.readline()
        assert first.startswith("truth:"), first
        port = int(first.rsplit(":", 1)[1])
        mav = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250, source_component=190)
        t0 = time.time()
        stop = threading.Event()

        def send():
            # Truth starts 0.4 s late and ends 0.5 s early, so frames at both ends have none.
            time.sleep(0.4)
            end = time.time() + 1.1
            while time.time() < end and not stop.is_set():
                now = time.time()
                x, y, z, yaw = truth_at(now, t0)
                q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
                mav.mav.att_pos_mocap_send(int(now * 1e6), q, x, y, z)
                time.sleep(0.01)

        sender = threading.Thread(target=send)
        sender.start()
        rest, _ = proc.communicate(timeout=30)
        stop.set()
        sender.join()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, rest
    assert "recorded" in rest, rest

    info = tomllib.loads((out / "dataset.toml").read_text())
    rec = info["generator"]["record_train"]
    assert info["source"] == "recorded"
    assert info["image"] == {"width_px": SIZE, "height_px": SIZE, "format": "png"}
    assert rec["frames"] == FRAMES
    assert rec["recorded"] + rec["dropped_no_truth"] == FRAMES
    assert rec["dropped_no_truth"] >= 10, rec  # ~0.4 s before the truth starts, ~0.5 s after it ends
    assert rec["recorded"] >= 20, rec
    assert info["splits"]["train"] == {"count": rec["recorded"], "sessions": [0]}

    lines = (out / "train" / "poses.csv").read_text().splitlines()
    assert lines[0] == "file,timestamp,x,y,z,yaw,roll,pitch,session"
    rows = [r.split(",") for r in lines[1:]]
    assert len(rows) == rec["recorded"]
    last_t = 0.0
    for r in rows:
        assert (out / "train" / r[0]).is_file()
        t, x, y, z, yaw = (float(v) for v in r[1:6])
        assert t > last_t
        last_t = t
        ex, ey, ez, eyaw = truth_at(t, t0)
        # The poses carry the sender's time (time_usec), so even one that waited while the recorder
        # was busy is placed where it was sent (the bound is 15 ms of motion).
        assert abs(x - ex) < 0.003 and abs(y - ey) < 0.003 and abs(z - ez) < 1e-4, (r, ex, ey)
        assert abs(math.atan2(math.sin(yaw - eyaw), math.cos(yaw - eyaw))) < 0.015, (r, eyaw)
        assert r[8] == "0"

    inspect = subprocess.run([str(blimp_bin()), "dataset", "--inspect", str(out)], capture_output=True, text=True, timeout=60)
    assert inspect.returncode == 0, inspect.stderr
    assert f"train: {rec['recorded']} frames, 1 sessions" in inspect.stdout, inspect.stdout
    assert (out / "coverage.png").stat().st_size > 1000
