"""The simulator never starves its own camera (issue 19, item 4): with both cores busy beside
it, `blimp sim --speed 4` slows simulated time instead of losing camera fixes, and says how
fast it really ran; and a ground station's 1 Hz heartbeat on the wall clock is not "lost" by a
vehicle whose clock runs five times faster."""

import csv
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from conftest import blimp_bin  # noqa: E402

mav = mavutil.mavlink


def cpu_hogs(n):
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def test_a_loaded_machine_slows_the_simulation_and_loses_no_fix(tmp_path):
    hogs = cpu_hogs(2)
    try:
        out = subprocess.run(
            [str(blimp_bin()), "sim", "--laps", "1", "--speed", "4", "--seed", "3", "--no-mavlink",
             "--no-zenoh", "--out", str(tmp_path / "out"), "--state-dir", str(tmp_path / "state")],
            capture_output=True, text=True, timeout=600)
    finally:
        for h in hogs:
            h.kill()
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "simulated time ran at" in out.stdout, out.stdout[-2000:]
    assert "failsafe" not in out.stdout, out.stdout
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["success"], report.get("failure")
    with open(tmp_path / "out" / "flight.csv") as f:
        rows = list(csv.DictReader(f))
    # Lock-step: every control step after the first carries the fix of the frame before it
    # (a frame whose network output is unusable counts as processed but gives no fix).
    steps = len(rows)
    frames = report["localizer"]["frames"]
    assert frames >= steps - 1, f"{frames} frames for {steps} control steps"
    no_fix = sum(1 for r in rows[1:] if r["fix_x_m"] == "")
    assert no_fix == report["localizer"]["unusable_frames"], (no_fix, report["localizer"])
    achieved = report["flight_time_s"] / report["wall_time_s"]
    assert 0.0 < achieved <= 4.2, achieved


def test_a_wall_clock_heartbeat_is_not_lost_at_five_times_speed(serve):
    _, g = serve(speed="5")
    s = g.wait("SYS_STATUS", timeout=10, cond=lambda s: s.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK)
    assert s is not None
    assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert g.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), 1.0) \
        == mav.MAV_RESULT_ACCEPTED
    mark = g.mark()
    # 8 s of wall clock with the usual 1 Hz heartbeat: 40 s of simulated time, gaps of 5 s.
    t0 = time.time()
    while time.time() - t0 < 8.0:
        g.recv(0.1)
    texts = g.statustexts(mark)
    assert not any("GCS link lost" in t for t in texts), texts
    # Silence is still noticed, on the wall clock: 6.5 s without a heartbeat (32 s simulated)
    # is more than GCS_TIMEOUT's 5 s. The last heartbeat went up to 1 s before the silence
    # began, so it is noticed 4-5 s in; on simulated time it would be 1 s in.
    lost = None
    t0 = time.time()
    while time.time() - t0 < 6.5 and lost is None:
        m = g.m.recv_match(blocking=True, timeout=0.1)
        if m is not None and m.get_type() == "STATUSTEXT" and "GCS link lost" in m.text:
            lost = time.time() - t0
    assert lost is not None, "6.5 s of silence went unnoticed"
    assert lost > 3.0, f"lost after {lost:.1f} s of wall clock: the timeout ran on simulated time"
