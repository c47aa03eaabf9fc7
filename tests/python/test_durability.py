"""Durable before acknowledged: a MISSION_ACK or PARAM_VALUE only goes out once the change is
on disk in the --state-dir, so a SIGKILL right after it always comes back with the new plan; a
kill at any other moment comes back with the old plan or the new one, never a mix, and leaves no
temporary file. Mission floats (inf, -inf, NaN) survive a restart bit for bit. A burst of
PARAM_SETs is written off the control thread: the pose telemetry keeps flowing."""

import json
import math
import random
import socket
import struct
import threading
import time

from conftest import blimp_bin  # noqa: F401  (the binary must exist)
from gcs import e7, item, mav, ned_to_global, opaque_id
from test_mission_qgc import origin_of

INF = float("inf")
NAN = float("nan")


def mission(origin, n_corners, height_m):
    """Takeoff, `n_corners` waypoints on a circle of 1 m around the room's origin, land: each
    try a different plan."""
    lat0, lon0 = origin
    items = [item(0, mav.MAV_CMD_NAV_TAKEOFF, params=(0.0, 0.0, 0.0, NAN), x=e7(lat0), y=e7(lon0), z=height_m)]
    for k in range(n_corners):
        a = 2 * math.pi * k / n_corners
        lat, lon = ned_to_global(origin, math.cos(a), math.sin(a))
        items.append(item(len(items), mav.MAV_CMD_NAV_WAYPOINT, params=(0.0, 0.25, 0.0, NAN),
                          x=e7(lat), y=e7(lon), z=height_m))
    items.append(item(len(items), mav.MAV_CMD_NAV_LAND, params=(0.0, 0.0, 0.0, NAN), x=e7(lat0), y=e7(lon0), z=0.0))
    return items


def f32(v):
    return struct.unpack("<f", struct.pack("<f", v))[0]


def same_f32(a, b):
    """Bit for bit as f32 (NaN payloads aside: pymavlink hands every NaN over as Python's)."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return struct.pack("<f", a) == struct.pack("<f", b)


def download_items(g):
    count, got = g.download()
    return count, [(i.seq, i.command, i.x, i.y, f32(i.z), tuple(f32(p) for p in (i.param1, i.param2, i.param3, i.param4)))
                   for i in got]


def as_tuples(items):
    return [(it["seq"], it["command"], it["x"], it["y"], f32(it["z"]),
             tuple(f32(it[f"param{k}"]) for k in range(1, 5))) for it in items]


def same_plan(a, b):
    return len(a) == len(b) and all(
        x[:4] == y[:4] and same_f32(x[4], y[4]) and all(same_f32(p, q) for p, q in zip(x[5], y[5]))
        for x, y in zip(a, b))


def temp_files(state):
    return sorted(p.name for p in state.iterdir() if ".tmp-" in p.name)


def kill(bridge):
    bridge.proc.kill()
    bridge.proc.wait()
    bridge.log.close()


def test_sigkill_right_after_mission_ack_always_keeps_the_new_plan(serve, tmp_path):
    state = tmp_path / "state-kill"
    previous = None
    for attempt in range(10):
        bridge, g = serve(state=state)
        if previous is not None:
            _, got = download_items(g)
            assert same_plan(got, previous), \
                f"try {attempt}: the plan ACKed before the SIGKILL is gone after the restart: {got}"
        items = mission(origin_of(g), 3 + attempt, 1.0 + 0.1 * attempt)
        ack, _ = g.upload(items)
        kill(bridge)  # the moment the ACK is read
        assert ack.type == mav.MAV_MISSION_ACCEPTED, f"upload refused: {ack.type} {g.statustexts()}"
        g.close()
        previous = as_tuples(items)
    bridge, g = serve(state=state)
    _, got = download_items(g)
    assert same_plan(got, previous), "the last ACKed plan is gone after the restart"
    assert temp_files(state) == [], f"temporary files left after the restart: {temp_files(state)}"


def test_sigkill_at_any_moment_leaves_the_old_or_the_new_plan(serve, tmp_path):
    state = tmp_path / "state-anytime"
    rng = random.Random(7)
    bridge, g = serve(state=state)
    origin = origin_of(g)
    old = mission(origin, 4, 1.2)
    ack, _ = g.upload(old)
    assert ack.type == mav.MAV_MISSION_ACCEPTED, f"upload refused: {ack.type} {g.statustexts()}"
    kill(bridge)
    g.close()
    outcomes = []
    for attempt in range(8):
        bridge, g = serve(state=state)
        _, now = download_items(g)
        new = mission(origin, 5 + attempt, 1.5)
        g.m.mav.mission_count_send(1, 1, len(new), mav.MAV_MISSION_TYPE_MISSION)
        deadline = time.time() + 5
        requested = set()
        while len(requested) < len(new) and time.time() < deadline:
            r = g.wait("MISSION_REQUEST_INT", timeout=0.5)
            if r is not None and r.seq not in requested:
                requested.add(r.seq)
                g.send_item(new[r.seq])
        # The last item is on its way: kill within the next 0-20 ms, before, during or after
        # the write.
        time.sleep(rng.uniform(0.0, 0.02))
        kill(bridge)
        g.close()
        bridge, g = serve(state=state)
        _, got = download_items(g)
        assert temp_files(state) == [], f"try {attempt}: temporary files left: {temp_files(state)}"
        if same_plan(got, as_tuples(new)):
            outcomes.append("new")
        else:
            assert same_plan(got, now), f"try {attempt}: neither the old nor the new plan: {got}"
            outcomes.append("old")
        kill(bridge)
        g.close()
    assert len(outcomes) == 8, outcomes
    print(f"kill at any moment: {outcomes}")


def test_infinite_mission_parameters_survive_a_restart(serve, tmp_path):
    state = tmp_path / "state-inf"
    bridge, g = serve(state=state)
    items = mission(origin_of(g), 4, 1.3)
    # Takeoff's params and a waypoint's pass radius are not interpreted: any float is kept.
    items[0].update(param1=INF, param2=-INF, param3=INF, param4=NAN)
    items[2].update(param3=-INF)
    ack, _ = g.upload(items)
    assert ack.type == mav.MAV_MISSION_ACCEPTED, f"upload refused: {ack.type} {g.statustexts()}"
    plan_id = opaque_id(ack)
    g.close()
    assert bridge.stop() == 0
    saved = json.loads((state / "mission.json").read_text())
    assert saved["items"][0]["params"] == ["inf", "-inf", "inf", None], saved["items"][0]
    _, g2 = serve(state=state)
    count, got = download_items(g2)
    assert opaque_id(count) == plan_id, "the plan's id changed across the restart"
    assert same_plan(got, as_tuples(items)), f"downloaded {got[:3]}"
    assert got[0][5][0] == INF and got[0][5][1] == -INF and got[2][5][2] == -INF, got[:3]


class RawGcs:
    """A ground station on a bare UDP socket: a thread stamps every datagram as it arrives
    (pymavlink's parser is too slow to time a burst) and, for each PARAM_VALUE, reads what
    the state directory holds at that moment."""

    def __init__(self, params_file):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
            if opt is None:
                continue
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, opt, 32 << 20)
                break
            except OSError:
                continue
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.params_file = params_file
        self.peer = None
        self.received = []  # (wall time, datagram, DIST_KP on disk if a PARAM_VALUE)
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        self.mav = mav.MAVLink(None, srcSystem=255, srcComponent=190)

    def _disk_value(self):
        try:
            return json.loads(self.params_file.read_text())["DIST_KP"]
        except (OSError, ValueError, KeyError):
            return None

    def _run(self):
        while not self.stop:
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            self.peer = addr
            t = time.monotonic()
            # MAVLink 2: message id in bytes 7..9; PARAM_VALUE is 22.
            is_param_value = len(data) > 10 and data[0] == 0xFD and data[7] == 22 and data[8] == 0 and data[9] == 0
            self.received.append((t, data, self._disk_value() if is_param_value else None))

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.peer)

    def messages(self):
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        out = []
        for t, data, disk in self.received:
            for m in parser.parse_buffer(data) or []:
                out.append((t, m, disk))
        return out

    def close(self):
        self.stop = True
        self.thread.join()
        self.sock.close()


def test_parameter_burst_does_not_stall_telemetry_and_is_on_disk_before_answered(bridge_factory, tmp_path):
    state = tmp_path / "state-burst"
    g = RawGcs(state / "params.json")
    try:
        bridge_factory("sim", "--serve", "--speed", "1", "--mavlink", f"udpout:127.0.0.1:{g.port}",
                       "--state-dir", str(state), "-q", "--no-zenoh")
        deadline = time.time() + 10
        while g.peer is None and time.time() < deadline:
            time.sleep(0.05)
        assert g.peer is not None, "no traffic from the bridge"
        g.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        time.sleep(1.0)
        n = 3000
        values = [f32(0.001 * k) for k in range(1, n + 1)]
        burst_start = time.monotonic()
        for v in values:
            g.send(mav.MAVLink_param_set_message(1, 1, b"DIST_KP", v, mav.MAV_PARAM_TYPE_REAL32))
        # Until the last value is answered (re-sent once if its datagram was lost).
        deadline = time.time() + 20
        resent = False
        while time.time() < deadline:
            time.sleep(0.2)
            answers = [m for _, m, _ in g.messages() if m.get_type() == "PARAM_VALUE" and m.param_id == "DIST_KP"]
            if any(same_f32(a.param_value, values[-1]) for a in answers):
                break
            if not resent and time.time() > deadline - 15:
                g.send(mav.MAVLink_param_set_message(1, 1, b"DIST_KP", values[-1], mav.MAV_PARAM_TYPE_REAL32))
                resent = True
        time.sleep(1.0)
        msgs = g.messages()
    finally:
        g.close()
    index = {struct.pack("<f", v): k for k, v in enumerate(values)}
    answered = [(t, m, disk) for t, m, disk in msgs
                if m.get_type() == "PARAM_VALUE" and m.param_id == "DIST_KP" and t >= burst_start]
    assert answered, "no PARAM_VALUE for the burst"
    assert same_f32(answered[-1][1].param_value, values[-1]), "the last value set is not the one answered last"
    for t, m, disk in answered:
        k = index.get(struct.pack("<f", f32(m.param_value)))
        assert k is not None, f"PARAM_VALUE {m.param_value} was never sent"
        assert disk is not None, f"PARAM_VALUE {m.param_value} arrived before params.json existed"
        j = index.get(struct.pack("<f", f32(disk)))
        assert j is not None and j >= k, \
            f"PARAM_VALUE {m.param_value} arrived while params.json still held {disk}"
    last_answer = answered[-1][0]
    poses = [t for t, m, _ in msgs if m.get_type() == "LOCAL_POSITION_NED"
             and burst_start - 0.5 <= t <= last_answer + 0.5]
    assert len(poses) > 10, f"only {len(poses)} LOCAL_POSITION_NED around the burst"
    worst = max(b - a for a, b in zip(poses, poses[1:]))
    print(f"{len(answered)} PARAM_VALUEs for {n} PARAM_SETs in {last_answer - burst_start:.3f} s; "
          f"worst LOCAL_POSITION_NED gap {worst * 1e3:.1f} ms")
    # The gap is seen from this Python process, which decodes the burst's ~2,000 PARAM_VALUEs
    # itself on the same 2 cores (70-170 ms measured here); the bridge's own control-step
    # lateness under this burst is 6 ms (`blimp bench robustness`). Before the writes left the
    # control thread it stalled 1.9 s; 250 ms stays far from that and below the gondola's
    # 0.5 s watchdog.
    assert worst <= 0.250, f"LOCAL_POSITION_NED stalled {worst * 1e3:.0f} ms during the burst"
