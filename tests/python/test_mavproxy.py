"""MAVProxy 1.8.75 typed at its prompt (its stdin) flies a mission on `blimp serve`:
`wp load`, `arm throttle`, `mode AUTO`, `mode RTL`. MAVProxy treats a MAV_TYPE_AIRSHIP that is
not PX4 as ArduPilot Blimp and sends Blimp's mode numbers; a pymavlink observer on a second
link checks what the vehicle does."""

import os
import queue
import subprocess
import sys
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from gcs import Gcs, ned_to_global, px4_mode, udpin_any_port  # noqa: E402

mav = mavutil.mavlink
MISSION = px4_mode(4, 4)
RTL = px4_mode(4, 5)


class MavProxy:
    """A MAVProxy process on `udpin:127.0.0.1:<port>`, its output read line by line."""

    def __init__(self, port, workdir):
        exe = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
        self.proc = subprocess.Popen(
            [sys.executable, exe, f"--master=udpin:127.0.0.1:{port}", f"--state-basedir={workdir}",
             "--default-modules=mode,wp,arm,fence,rally,param,cmdlong,misc,log"],
            cwd=workdir, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1)
        self.lines = []
        self._q = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self._q.put(line.rstrip("\n"))

    def type(self, command):
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, text, timeout):
        """Waits for an output line containing `text`; returns it."""
        deadline = time.time() + timeout
        for line in self.lines:
            if text in line:
                return line
        while time.time() < deadline:
            try:
                line = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            self.lines.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy never printed {text!r}; it printed:\n" + "\n".join(self.lines[-40:]))

    def drain(self):
        while True:
            try:
                self.lines.append(self._q.get_nowait())
            except queue.Empty:
                return self.lines

    def stop(self):
        if self.proc.poll() is None:
            try:
                self.type("exit")
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def test_mavproxy_flies_a_mission_from_its_prompt(bridge_factory, tmp_path):
    mp_conn, mp_port = udpin_any_port()
    mp_conn.close()  # MAVProxy binds it itself
    obs = Gcs(system=254, component=190)
    bridge_factory("serve", "--speed", "2", "--mavlink", f"udpout:127.0.0.1:{mp_port}",
                   "--mavlink", f"udpout:127.0.0.1:{obs.port}", "--state-dir", str(tmp_path / "state"), "-q")
    mp = MavProxy(mp_port, str(tmp_path))
    try:
        obs.connect()
        o = obs.wait("GPS_GLOBAL_ORIGIN", timeout=10)
        origin = (o.latitude / 1e7, o.longitude / 1e7)
        mp.expect("online system 1", timeout=20)

        # A QGC WPL 110 file as MAVProxy writes them: takeoff, two waypoints.
        lines = ["QGC WPL 110"]
        for seq, (cmd, n, e) in enumerate([(mav.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0),
                                          (mav.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0),
                                          (mav.MAV_CMD_NAV_WAYPOINT, 1.0, 1.0)]):
            lat, lon = ned_to_global(origin, n, e)
            lines.append("\t".join(str(v) for v in (
                seq, int(seq == 0), mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, cmd, 0, 0.25 if seq else 0, 0, 0,
                f"{lat:.7f}", f"{lon:.7f}", 1.2, 1)))
        wpl = tmp_path / "square.txt"
        wpl.write_text("\n".join(lines) + "\n")

        mp.type(f"wp load {wpl}")
        mp.expect("Sent all 3 waypoints", timeout=20)
        count, items = obs.download()
        assert count.count == 3 and items[0].command == mav.MAV_CMD_NAV_TAKEOFF

        mp.type("arm throttle")
        hb = obs.wait("HEARTBEAT", timeout=5, cond=lambda h: h.get_srcComponent() == 1
                      and h.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None, "MAVProxy's `arm throttle` did not arm"

        mp.type("mode AUTO")
        assert obs.wait("HEARTBEAT", timeout=5, cond=lambda h: h.get_srcComponent() == 1
                        and h.custom_mode == MISSION) is not None, "`mode AUTO` did not start the mission"
        reached = obs.wait("MISSION_ITEM_REACHED", timeout=60, cond=lambda r: r.seq == 2)
        assert reached is not None, "the mission's last waypoint was never reached"

        mp.type("mode RTL")
        assert obs.wait("HEARTBEAT", timeout=5, cond=lambda h: h.get_srcComponent() == 1
                        and h.custom_mode == RTL) is not None, "`mode RTL` did not return"
        landed = obs.wait("HEARTBEAT", timeout=90, cond=lambda h: h.get_srcComponent() == 1
                          and not h.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        assert landed is not None, "never landed and disarmed after RTL"

        out = "\n".join(mp.drain())
        assert "ACCEPTED" in out
        for bad in ("fence breach", "UNSUPPORTED", "DENIED", "Unknown mode"):
            assert bad not in out, f"MAVProxy printed {bad!r}:\n{out[-3000:]}"
    finally:
        mp.stop()
        obs.close()
