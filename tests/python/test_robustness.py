"""Links that survive (issue 16), against the release binary with real pymavlink clients:
a serial ground station whose line goes away, a flood from 300 UDP source ports, and a 56 kB
datagram of PARAM_REQUEST_LIST frames and garbage. Every test runs at real time (--speed 1), on
loopback, and stops by itself."""

import multiprocessing
import os
import socket
import time

import pytest

from conftest import free_udp_port
from gcs import Gcs, mav, mavutil

POSE = "LOCAL_POSITION_NED"


def position_gaps(conn, seconds, heartbeat=None, texts=None):
    """Reads `conn` for `seconds`; returns (number of LOCAL_POSITION_NED, worst gap in s between
    two of them, or from the start to the first). `heartbeat()` is called about once a second;
    STATUSTEXT texts are appended to `texts`."""
    start = time.time()
    last = start
    worst = 0.0
    count = 0
    last_hb = 0.0
    while time.time() - start < seconds:
        if heartbeat is not None and time.time() - last_hb >= 1.0:
            heartbeat()
            last_hb = time.time()
        msg = conn.recv_match(blocking=True, timeout=0.05)
        if msg is None:
            continue
        if msg.get_type() == POSE:
            now = time.time()
            worst = max(worst, now - last)
            last = now
            count += 1
        elif msg.get_type() == "STATUSTEXT" and texts is not None:
            texts.append(msg.text)
    return count, max(worst, time.time() - last)


def gcs_udpout(port):
    """A pymavlink GCS that sends to the bridge's `udpin` port (sysid 255, compid 190)."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    conn.target_system, conn.target_component = 1, 1
    return conn


def gcs_heartbeat(conn):
    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def wait_connected(conn, timeout=10.0):
    """Heartbeats until the bridge answers (it learns our address from the first datagram)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        gcs_heartbeat(conn)
        if conn.recv_match(type=POSE, blocking=True, timeout=0.2) is not None:
            return
    raise AssertionError("the bridge never streamed to the udpin ground station")


def frame_bytes(msg, seq=0):
    """One MAVLink 2 frame of `msg` from system 200 (not a heartbeat: it earns no peer slot)."""
    link = mav.MAVLink(None, srcSystem=200, srcComponent=1)
    link.seq = seq
    return bytes(msg.pack(link))


def flood(port, seconds, rounds_per_s, n_ports=300):
    """Child process: `n_ports` sockets each send one datagram per round to the bridge
    (valid PARAM_REQUEST_READ frames and garbage), `rounds_per_s` rounds a second."""
    socks = []
    for _ in range(n_ports):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
    frame = frame_bytes(mav.MAVLink_param_request_read_message(1, 1, b"BLIMP_NONE", -1))
    garbage = bytes(range(7, 47))
    end = time.time() + seconds
    while time.time() < end:
        t0 = time.time()
        for i, s in enumerate(socks):
            try:
                s.sendto(frame if i % 2 else garbage, ("127.0.0.1", port))
            except OSError:
                pass
        time.sleep(max(0.0, 1.0 / rounds_per_s - (time.time() - t0)))


def start_bridge(bridge_factory, tmp_path, *mavlink):
    args = ["sim", "--serve", "--speed", "1", "--state-dir", str(tmp_path / "state"), "-q"]
    for m in mavlink:
        args += ["--mavlink", m]
    return bridge_factory(*args)


def test_serial_gcs_line_closed_bridge_keeps_running_and_streaming(bridge_factory, tmp_path):
    # GIVEN a bridge with a serial ground station on a pty and a UDP ground station
    master, slave = os.openpty()
    slave_path = os.ttyname(slave)
    g = Gcs()
    try:
        bridge = start_bridge(bridge_factory, tmp_path, f"serial:{slave_path}:115200", f"udpout:127.0.0.1:{g.port}")
        g.connect()
        os.set_blocking(master, False)
        deadline = time.time() + 5.0
        heard = b""
        while len(heard) < 20 and time.time() < deadline:
            try:
                heard += os.read(master, 4096)
            except BlockingIOError:
                time.sleep(0.02)
        assert len(heard) >= 20, "the bridge sent nothing on the serial line"
        mark = g.mark()

        # WHEN the serial ground station's end of the line closes
        os.close(master)
        os.close(slave)
        master = None

        # THEN the bridge keeps running and keeps streaming on UDP, and says the line was lost
        texts = g.statustexts(mark)
        count, worst = position_gaps(g.m, 3.0, heartbeat=lambda: g.heartbeat(force=True), texts=texts)
        assert bridge.proc.poll() is None, f"the bridge exited with {bridge.proc.returncode}"
        assert count >= 30, f"only {count} {POSE} in 3 s after the line closed"
        assert worst < 0.5, f"{POSE} stalled {worst:.3f} s after the line closed"
        said = "".join(texts)
        assert f"serial:{slave_path}:115200 lost: " in said and "; reopening" in said, texts
    finally:
        if master is not None:
            os.close(master)
            os.close(slave)
        g.close()


def test_heartbeat_gcs_keeps_its_telemetry_through_a_300_port_flood(bridge_factory, tmp_path):
    port = free_udp_port()
    start_bridge(bridge_factory, tmp_path, f"udpin:127.0.0.1:{port}")
    conn = gcs_udpout(port)
    try:
        wait_connected(conn)
        base_count, base_worst = position_gaps(conn, 1.0, heartbeat=lambda: gcs_heartbeat(conn))
        assert base_count >= 10, base_count

        # WHEN 300 other source ports send 10 datagrams a second each (3000/s) for 4 s
        p = multiprocessing.get_context("spawn").Process(target=flood, args=(port, 4.0, 10.0))
        p.start()
        try:
            time.sleep(0.5)  # the flood is under way
            count, worst = position_gaps(conn, 3.0, heartbeat=lambda: gcs_heartbeat(conn))
        finally:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()

        # THEN the GCS, a heartbeat peer, keeps receiving at the pose rate
        print(f"pose: {base_count}/s before, {count / 3.0:.1f}/s during the flood; worst gap {worst * 1e3:.0f} ms "
              f"(before: {base_worst * 1e3:.0f} ms)")
        assert count >= 0.8 * 3.0 * base_count, f"{count} in 3 s under the flood, {base_count} in 1 s before"
        assert worst < 0.25, f"worst {POSE} gap {worst:.3f} s under the flood"
    finally:
        conn.close()


def test_56kb_datagram_of_param_request_list_does_not_stall_telemetry(bridge_factory, tmp_path):
    port = free_udp_port()
    bridge = start_bridge(bridge_factory, tmp_path, f"udpin:127.0.0.1:{port}")
    conn = gcs_udpout(port)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        wait_connected(conn)
        frame = frame_bytes(mav.MAVLink_param_request_list_message(1, 1))
        garbage = bytes(range(256)) * 2
        datagram = b""
        while len(datagram) + len(frame) + len(garbage) <= 56_000:
            datagram += frame * 50 + garbage
        assert len(datagram) > 50_000

        # WHEN one 56 kB datagram of PARAM_REQUEST_LIST frames and garbage arrives each second
        gaps, counts = [], []
        for _ in range(3):
            attacker.sendto(datagram, ("127.0.0.1", port))
            count, worst = position_gaps(conn, 1.0, heartbeat=lambda: gcs_heartbeat(conn))
            gaps.append(worst)
            counts.append(count)
        # THEN the bridge survives and telemetry flows at the pose rate once the storm is over ...
        assert bridge.proc.poll() is None, f"the bridge exited with {bridge.proc.returncode}"
        after, _ = position_gaps(conn, 3.0, heartbeat=lambda: gcs_heartbeat(conn))
        assert after >= 60, f"{after} {POSE} in the 3 s after the storm"
        print(f"worst {POSE} gaps after each 56 kB datagram: {[round(g * 1e3) for g in gaps]} ms, "
              f"{counts} per second; {after} in the 3 s after")
        # ... and never stalls (bounded polls and the paced parameter stream): the gap is seen
        # from this Python process on the same 2 cores, so the bound is 250 ms, far below the
        # 3 s stall before and the gondola's 0.5 s watchdog; the bridge's own control-step
        # lateness is measured by `blimp bench robustness` (under 33 ms).
        assert max(gaps) < 0.25, gaps
    finally:
        attacker.close()
        conn.close()


class LossyProxy:
    """A UDP proxy between a ground station and the bridge's `udpin` port that drops each
    datagram with probability `loss` in both directions (seeded), in a thread."""

    def __init__(self, bridge_port, loss, seed=16):
        import random
        import threading
        self.rng = random.Random(seed)
        self.loss = loss
        self.bridge = ("127.0.0.1", bridge_port)
        self.sock_gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_gcs.bind(("127.0.0.1", 0))
        self.sock_gcs.settimeout(0.05)
        self.sock_up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_up.bind(("127.0.0.1", 0))
        self.sock_up.settimeout(0.05)
        self.port = self.sock_gcs.getsockname()[1]
        self.gcs_addr = None
        self.dropped = 0
        self.passed = 0
        self.running = True
        self.threads = [threading.Thread(target=self._up, daemon=True),
                        threading.Thread(target=self._down, daemon=True)]
        for t in self.threads:
            t.start()

    def _keep(self):
        if self.rng.random() < self.loss:
            self.dropped += 1
            return False
        self.passed += 1
        return True

    def _up(self):
        while self.running:
            try:
                data, addr = self.sock_gcs.recvfrom(65536)
            except OSError:
                continue
            self.gcs_addr = addr
            if self._keep():
                self.sock_up.sendto(data, self.bridge)

    def _down(self):
        while self.running:
            try:
                data, _ = self.sock_up.recvfrom(65536)
            except OSError:
                continue
            if self.gcs_addr is not None and self._keep():
                self.sock_gcs.sendto(data, self.gcs_addr)

    def close(self):
        self.running = False
        for t in self.threads:
            t.join(timeout=1.0)
        self.sock_gcs.close()
        self.sock_up.close()


def test_a_15_percent_lossy_link_still_uploads_sets_and_downloads(bridge_factory, tmp_path):
    """A mission upload, a parameter set and a download over a link that loses 15 % of the
    datagrams each way: the protocols' retries carry them through, nothing is half-applied."""
    from gcs import item, diff_items
    port = free_udp_port()
    bridge = start_bridge(bridge_factory, tmp_path, f"udpin:127.0.0.1:{port}")
    proxy = LossyProxy(port, 0.15)
    conn = gcs_udpout(proxy.port)
    try:
        wait_connected(conn)
        items = [item(i, mav.MAV_CMD_NAV_WAYPOINT, frame=mav.MAV_FRAME_LOCAL_NED,
                      x=int(n * 1e4), y=int(e * 1e4), z=-1.5)
                 for i, (n, e) in enumerate([(1, 1), (1, -1), (-1, -1), (-1, 1)] * 5)]
        # Upload: MISSION_COUNT, then each item the vehicle asks for (it re-asks after a loss).
        done = False
        for attempt in range(5):
            conn.mav.mission_count_send(1, 1, len(items), mav.MAV_MISSION_TYPE_MISSION)
            deadline = time.time() + 20
            while time.time() < deadline:
                gcs_heartbeat(conn)
                msg = conn.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                                      blocking=True, timeout=0.5)
                if msg is None:
                    continue
                if msg.get_type() == "MISSION_ACK":
                    if msg.type == mav.MAV_MISSION_ERROR:
                        # The vehicle gave up after its retries (six losses in a row, or this
                        # client stalled on a loaded machine): start the upload again, as
                        # QGroundControl does. The old plan stays until one succeeds.
                        break
                    assert msg.type == mav.MAV_MISSION_ACCEPTED, msg
                    done = True
                    break
                it = items[msg.seq]
                conn.mav.mission_item_int_send(1, 1, it["seq"], it["frame"], it["command"], it["current"],
                                               it["autocontinue"], it["param1"], it["param2"], it["param3"],
                                               it["param4"], it["x"], it["y"], it["z"],
                                               mav.MAV_MISSION_TYPE_MISSION)
            if done:
                break
        assert done, "upload never acknowledged over the lossy link"

        # A parameter set, repeated until its PARAM_VALUE comes back (as ground stations do).
        got = None
        for _ in range(20):
            conn.mav.param_set_send(1, 1, b"NAV_ACC_RAD", 0.3, mav.MAV_PARAM_TYPE_REAL32)
            msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if msg is not None and msg.param_id == "NAV_ACC_RAD":
                got = msg.param_value
                break
        assert got is not None and abs(got - 0.3) < 1e-6, got

        # Download: MISSION_REQUEST_LIST, then every item (re-requested when lost).
        received = {}
        count = None
        deadline = time.time() + 60
        conn.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
        while time.time() < deadline and (count is None or len(received) < count):
            msg = conn.recv_match(type=["MISSION_COUNT", "MISSION_ITEM_INT"], blocking=True, timeout=0.3)
            if msg is None:
                if count is None:
                    conn.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
                else:
                    missing = min(set(range(count)) - set(received))
                    conn.mav.mission_request_int_send(1, 1, missing, mav.MAV_MISSION_TYPE_MISSION)
                continue
            if msg.get_type() == "MISSION_COUNT":
                count = msg.count
                if len(received) < count:
                    conn.mav.mission_request_int_send(1, 1, min(set(range(count)) - set(received)),
                                                      mav.MAV_MISSION_TYPE_MISSION)
            else:
                received[msg.seq] = msg
                if count is not None and len(received) < count:
                    conn.mav.mission_request_int_send(1, 1, min(set(range(count)) - set(received)),
                                                      mav.MAV_MISSION_TYPE_MISSION)
        conn.mav.mission_ack_send(1, 1, mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_TYPE_MISSION)
        assert count == len(items), count
        assert diff_items(items, [received[i] for i in range(count)]) == [], "downloaded plan differs"
        assert proxy.dropped > 10, f"the proxy dropped only {proxy.dropped} datagrams"
        assert bridge.proc.poll() is None
    finally:
        conn.close()
        proxy.close()
