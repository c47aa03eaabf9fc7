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

import pytest
from pymavlink import mavutil

from conftest import blimp_bin

os.environ.setdefault("MAVLINK20", "1")

FRAMES = 60  # 2 s at 30 Hz
SIZE = 32


def write_png(path: pathlib.Path, rgb: tuple, size: int = SIZE) -> None:
    """A size x size PNG of one colour with a gradient, without any imaging library."""
    rows = b"".join(b"\x00" + bytes(c for x in range(size) for c in (rgb[0], (x * 8) % 256, rgb[2])) for _ in range(size))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", size, size, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def truth_at(t: float, t0: float):
    """The motion-capture trajectory: x, y linear in time, yaw turning at 1 rad/s."""
    s = t - t0
    yaw = math.atan2(math.sin(1.0 * s), math.cos(1.0 * s))
    return 0.2 * s - 0.5, -0.1 * s + 0.3, -1.5, yaw


def camera_folder(tmp_path, size: int = SIZE) -> pathlib.Path:
    frames = tmp_path / f"frames{size}"
    if not frames.exists():
        frames.mkdir()
        for i in range(FRAMES):
            write_png(frames / f"frame{i:03}.png", (i * 4 % 256, 0, 255 - i * 4 % 256), size)
    return frames


def record(frames, out, *extra):
    """One `blimp record` of the replayed `frames` into `out`, the truth sent from 0.4 s to
    1.5 s after the start: (exit status, output, the start time of the truth trajectory)."""
    proc = subprocess.Popen(
        [str(blimp_bin()), "record", "--camera", f"dir:{frames}", "--truth", "udpin:127.0.0.1:0", "--out", str(out), "--format", "png", "--rate", "30", "--tolerance", "0.05", "--quiet", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    t0 = time.time()
    try:
        first = proc.stdout.readline()
        if not first.startswith("truth:"):
            rest, _ = proc.communicate(timeout=30)
            return proc.returncode, first + rest, t0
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
    return proc.returncode, rest, t0


@pytest.mark.parametrize("every_s", [None, 0.25])
def test_record_pairs_frames_with_interpolated_mocap(tmp_path, every_s):
    """Every frame with a truth pose around it is written (with `--every S`, only those at least
    S after the last one written)."""
    out = tmp_path / "dataset"
    code, rest, t0 = record(camera_folder(tmp_path), out, *([] if every_s is None else ["--every", str(every_s)]))
    assert code == 0, rest
    assert "recorded" in rest, rest

    info = tomllib.loads((out / "dataset.toml").read_text())
    rec = info["generator"]["record_train_session0"]
    assert info["source"] == "recorded"
    assert info["image"] == {"width_px": SIZE, "height_px": SIZE, "format": "png"}
    assert rec["frames"] == FRAMES
    assert rec["recorded"] + rec["dropped_no_truth"] + rec["thinned"] == FRAMES
    assert rec["dropped_no_truth"] >= 10, rec  # ~0.4 s before the truth starts, ~0.5 s after it ends
    if every_s is None:
        assert rec["recorded"] >= 20 and rec["thinned"] == 0 and "every_s" not in rec, rec
    else:
        # About 1.1 s of truth: 4 or 5 frames a quarter second apart, the rest left out.
        assert 3 <= rec["recorded"] <= 5 and rec["thinned"] >= 15 and rec["every_s"] == every_s, rec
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
        if every_s is not None and last_t > 0.0:
            assert t - last_t >= every_s, (t, last_t)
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


def test_a_second_session_is_added_to_the_split_and_a_repeated_one_refused(tmp_path):
    """`--session 1` into the split session 0 made: both sessions' frames, none replaced; then
    `--session 1` again is refused before the camera starts, and the split is as it was."""
    frames, out = camera_folder(tmp_path), tmp_path / "dataset"
    code, rest, _ = record(frames, out)
    assert code == 0, rest
    first = (out / "train" / "poses.csv").read_text().splitlines()
    first_bytes = {r.split(",")[0]: (out / "train" / r.split(",")[0]).read_bytes() for r in first[1:]}

    code, rest, _ = record(frames, out, "--session", "1")
    assert code == 0, rest
    info = tomllib.loads((out / "dataset.toml").read_text())
    lines = (out / "train" / "poses.csv").read_text().splitlines()
    assert lines[: len(first)] == first, "the first session's rows are kept as they were"
    added = [r.split(",") for r in lines[len(first):]]
    assert added and all(r[8] == "1" for r in added), added
    assert not {r[0] for r in added} & set(first_bytes), "new frames get new names"
    for name, data in first_bytes.items():
        assert (out / "train" / name).read_bytes() == data
    s0, s1 = info["generator"]["record_train_session0"], info["generator"]["record_train_session1"]
    assert info["splits"]["train"] == {"count": s0["recorded"] + s1["recorded"], "sessions": [0, 1]}
    inspect = subprocess.run([str(blimp_bin()), "dataset", "--inspect", str(out)], capture_output=True, text=True, timeout=60)
    assert inspect.returncode == 0, inspect.stderr
    assert f"train: {len(lines) - 1} frames, 2 sessions" in inspect.stdout, inspect.stdout

    before = (out / "train" / "poses.csv").read_text(), (out / "dataset.toml").read_text()
    code, rest, _ = record(frames, out, "--session", "1")
    assert code != 0 and "already holds session 1" in rest, rest
    assert ((out / "train" / "poses.csv").read_text(), (out / "dataset.toml").read_text()) == before


@pytest.mark.parametrize("split", ["train", "test"])
def test_frames_of_another_size_are_refused_before_anything_is_written(tmp_path, split):
    """A camera whose frames are not the dataset's size adds nothing, whether it records
    into the existing split (as another session) or starts a new one."""
    out = tmp_path / "dataset"
    code, rest, _ = record(camera_folder(tmp_path), out)
    assert code == 0, rest
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    code, rest, _ = record(camera_folder(tmp_path, SIZE // 2), out, "--split", split, "--session", "1")
    assert code != 0 and "nothing added" in rest and "dataset.toml" in rest, rest
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before, "no frame written, nothing changed"
