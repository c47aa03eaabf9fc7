"""A small pymavlink ground station for the real-client tests: connects to a bridge that sends to
us (`--mavlink udpout:127.0.0.1:PORT`, we listen with `udpin`), keeps every message it reads so a
test can look for a STATUSTEXT after the fact, sends a GCS HEARTBEAT at 1 Hz like QGroundControl,
and speaks the command, parameter and mission protocols the way QGroundControl does."""

import math
import os
import struct
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
EARTH_RADIUS_M = 6378137.0


def ned_to_global(origin, north_m, east_m):
    """(lat, lon) in degrees of a point `north_m`/`east_m` from `origin` = (lat, lon)."""
    lat0, lon0 = origin
    lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon


def payload(msg):
    """The received payload, zero-extended to 255 bytes (MAVLink 2 trims trailing zeros)."""
    buf = bytes(msg.get_msgbuf())
    if buf[0] == 0xFD:
        body = buf[10:10 + buf[1]]
    else:
        body = buf[6:6 + buf[1]]
    return body + bytes(255 - len(body))


def ext_u32(msg, offset):
    """A uint32 extension field pymavlink 2.4.50's dialect does not know (e.g. the opaque ids
    added to MISSION_ACK, MISSION_COUNT and MISSION_CURRENT), read from the wire bytes."""
    return struct.unpack_from("<I", payload(msg), offset)[0]


def opaque_id(msg):
    """opaque_id of MISSION_ACK or MISSION_COUNT; (mission_id, fence_id, rally_points_id) of
    MISSION_CURRENT."""
    t = msg.get_type()
    if t == "MISSION_ACK":
        return ext_u32(msg, 4)
    if t == "MISSION_COUNT":
        return ext_u32(msg, 5)
    if t == "MISSION_CURRENT":
        return ext_u32(msg, 6), ext_u32(msg, 10), ext_u32(msg, 14)
    raise ValueError(t)


def udpin_any_port(**kwargs):
    """A pymavlink `udpin` connection on a port the kernel picked, and that port.

    Bind it before starting the bridge that sends to it. Picking a free port, closing it and
    binding it again after the bridge started races with every socket that asks the kernel for
    a free port meanwhile -- the bridge's own sending socket among them (CI once failed with
    EADDRINUSE that way)."""
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", **kwargs)
    return conn, conn.port.getsockname()[1]


def e7(deg):
    return int(round(deg * 1e7))


class Gcs:
    """One pymavlink connection playing a ground station (sysid 255, compid 190 unless told).

    Listens on `self.port` from construction on: start the bridge sending there, then call
    `connect()`."""

    def __init__(self, system=255, component=190):
        self.m, self.port = udpin_any_port(source_system=system, source_component=component)
        self.seen = []  # every message read, in order (type filters never drop anything)
        self._last_hb = 0.0

    def connect(self, timeout=10.0):
        """Waits for the bridge's autopilot HEARTBEAT, checks it, and answers with ours."""
        hb = self.wait("HEARTBEAT", timeout=timeout, cond=lambda h: h.get_srcComponent() == 1)
        assert hb is not None, f"no HEARTBEAT from the bridge on udp port {self.port} within {timeout} s"
        assert hb.type == mav.MAV_TYPE_AIRSHIP, hb
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1), hb
        assert hb.mavlink_version == 3, hb
        self.m.target_system, self.m.target_component = 1, 1
        self.heartbeat(force=True)
        return self

    def close(self):
        self.m.close()

    def heartbeat(self, force=False):
        now = time.time()
        if force or now - self._last_hb >= 1.0:
            self._last_hb = now
            self.m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def recv(self, timeout):
        """The next message (any type), or None after `timeout` s."""
        self.heartbeat()
        msg = self.m.recv_match(blocking=True, timeout=timeout)
        if msg is not None and msg.get_type() != "BAD_DATA":
            self.seen.append(msg)
            return msg
        return None

    def wait(self, types, timeout=5.0, cond=None):
        """The first message of `types` (a name or a list) for which `cond` holds."""
        if isinstance(types, str):
            types = [types]
        deadline = time.time() + timeout
        while time.time() < deadline:
            msg = self.recv(min(0.2, max(0.01, deadline - time.time())))
            if msg is not None and msg.get_type() in types and (cond is None or cond(msg)):
                return msg
        return None

    def drain(self, seconds):
        """Reads everything for `seconds`; returns what was read."""
        start = len(self.seen)
        deadline = time.time() + seconds
        while time.time() < deadline:
            self.recv(min(0.1, max(0.01, deadline - time.time())))
        return self.seen[start:]

    def statustexts(self, since=0):
        return [m.text for m in self.seen[since:] if m.get_type() == "STATUSTEXT"]

    def mark(self):
        return len(self.seen)

    # ---- commands ----

    def command_long(self, cmd, *params, confirmation=0, timeout=3.0):
        """Sends COMMAND_LONG; returns (COMMAND_ACK, seconds it took)."""
        p = list(params) + [0.0] * (7 - len(params))
        t0 = time.time()
        self.m.mav.command_long_send(1, 1, cmd, confirmation, *p)
        ack = self.wait("COMMAND_ACK", timeout=timeout, cond=lambda a: a.command == cmd)
        assert ack is not None, f"no COMMAND_ACK for command {cmd} within {timeout} s"
        return ack, time.time() - t0

    def command_int(self, cmd, frame, params, x, y, z, timeout=3.0):
        t0 = time.time()
        self.m.mav.command_int_send(1, 1, frame, cmd, 0, 0, *params, x, y, z)
        ack = self.wait("COMMAND_ACK", timeout=timeout, cond=lambda a: a.command == cmd)
        assert ack is not None, f"no COMMAND_ACK for COMMAND_INT {cmd} within {timeout} s"
        return ack, time.time() - t0

    def command(self, cmd, *params, timeout=3.0):
        return self.command_long(cmd, *params, timeout=timeout)[0].result

    # ---- parameters ----

    def param_list(self, timeout=15.0):
        """PARAM_REQUEST_LIST; returns {index: PARAM_VALUE} once every index of param_count
        arrived, re-requesting missing ones by index the way QGroundControl does."""
        self.m.mav.param_request_list_send(1, 1)
        got = {}
        count = None
        deadline = time.time() + timeout
        last_new = time.time()
        while time.time() < deadline:
            msg = self.wait("PARAM_VALUE", timeout=0.5)
            if msg is not None:
                if count is None:
                    count = msg.param_count
                assert msg.param_count == count, f"param_count changed: {count} -> {msg.param_count}"
                if msg.param_index not in got:
                    last_new = time.time()
                got[msg.param_index] = msg
            if count is not None and len(got) == count:
                return got, count
            if count is not None and time.time() - last_new > 2.0:
                for i in range(count):
                    if i not in got:
                        self.m.mav.param_request_read_send(1, 1, b"", i)
                last_new = time.time()
        raise AssertionError(f"parameter list incomplete: {sorted(got)} of {count}")

    def param_read(self, name, timeout=3.0):
        self.m.mav.param_request_read_send(1, 1, name.encode(), -1)
        msg = self.wait("PARAM_VALUE", timeout=timeout, cond=lambda p: p.param_id == name)
        assert msg is not None, f"no PARAM_VALUE for {name}"
        return msg

    def param_set(self, name, value, ptype=mav.MAV_PARAM_TYPE_REAL32, timeout=3.0):
        self.m.mav.param_set_send(1, 1, name.encode(), value, ptype)
        msg = self.wait("PARAM_VALUE", timeout=timeout, cond=lambda p: p.param_id == name)
        assert msg is not None, f"no PARAM_VALUE after PARAM_SET {name}"
        return msg

    # ---- missions ----

    def upload(self, items, mission_type=mav.MAV_MISSION_TYPE_MISSION, timeout=15.0):
        """Uploads `items` (dicts of MISSION_ITEM_INT fields, seq = index) answering each
        MISSION_REQUEST_INT (or MISSION_REQUEST) with MISSION_ITEM_INT; resends the COUNT if
        nothing comes (as QGroundControl does). Returns (MISSION_ACK, seqs requested)."""
        self.m.mav.mission_count_send(1, 1, len(items), mission_type)
        requested = []
        deadline = time.time() + timeout
        last = time.time()
        while time.time() < deadline:
            r = self.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], timeout=0.5,
                          cond=lambda r: r.mission_type == mission_type)
            if r is None:
                if not requested and time.time() - last > 1.5:
                    self.m.mav.mission_count_send(1, 1, len(items), mission_type)
                    last = time.time()
                continue
            if r.get_type() == "MISSION_ACK":
                return r, requested
            assert r.get_type() == "MISSION_REQUEST_INT", \
                "the bridge must ask with MISSION_REQUEST_INT (MAVSDK NACKs MISSION_REQUEST)"
            requested.append(r.seq)
            assert 0 <= r.seq < len(items), f"request for seq {r.seq} of {len(items)}"
            self.send_item(items[r.seq])
        raise AssertionError(f"upload did not finish; requested {requested}")

    def send_item(self, it):
        self.m.mav.mission_item_int_send(
            1, 1, it["seq"], it["frame"], it["command"], it["current"], it["autocontinue"],
            it["param1"], it["param2"], it["param3"], it["param4"], it["x"], it["y"], it["z"],
            it["mission_type"],
        )

    def download(self, mission_type=mav.MAV_MISSION_TYPE_MISSION, timeout=15.0):
        """MISSION_REQUEST_LIST, MISSION_COUNT, one MISSION_REQUEST_INT per item (retried),
        MISSION_ACK. Returns (MISSION_COUNT, [MISSION_ITEM_INT])."""
        deadline = time.time() + timeout
        count = None
        while count is None and time.time() < deadline:
            self.m.mav.mission_request_list_send(1, 1, mission_type)
            count = self.wait("MISSION_COUNT", timeout=1.5, cond=lambda c: c.mission_type == mission_type)
        assert count is not None, "no MISSION_COUNT for MISSION_REQUEST_LIST"
        items = []
        for seq in range(count.count):
            item = None
            while item is None and time.time() < deadline:
                self.m.mav.mission_request_int_send(1, 1, seq, mission_type)
                item = self.wait(["MISSION_ITEM_INT", "MISSION_ITEM"], timeout=1.0,
                                 cond=lambda i: i.seq == seq and i.mission_type == mission_type)
            assert item is not None, f"no item {seq} in download"
            assert item.get_type() == "MISSION_ITEM_INT", "download must answer with MISSION_ITEM_INT"
            items.append(item)
        self.m.mav.mission_ack_send(1, 1, mav.MAV_MISSION_ACCEPTED, mission_type, 0)
        return count, items


def item(seq, command, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, params=(0.0, 0.0, 0.0, 0.0),
         x=0, y=0, z=0.0, current=None, autocontinue=1, mission_type=mav.MAV_MISSION_TYPE_MISSION):
    return dict(seq=seq, frame=frame, command=command,
                current=int(seq == 0) if current is None else current, autocontinue=autocontinue,
                param1=params[0], param2=params[1], param3=params[2], param4=params[3],
                x=x, y=y, z=z, mission_type=mission_type)


FIELDS = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3",
          "param4", "x", "y", "z", "mission_type")


def same_float(a, b):
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= 1e-6 * max(1.0, abs(a))


def diff_items(sent, got):
    """Field-by-field differences between uploaded dicts and downloaded MISSION_ITEM_INTs."""
    diffs = []
    if len(sent) != len(got):
        diffs.append(f"count {len(sent)} uploaded, {len(got)} downloaded")
    for s, g in zip(sent, got):
        for f in FIELDS:
            a, b = s[f], getattr(g, f)
            ok = same_float(float(a), float(b)) if isinstance(a, float) else a == b
            if not ok:
                diffs.append(f"seq {s['seq']} {f}: uploaded {a!r}, downloaded {b!r}")
    return diffs


def px4_mode(main, sub=0):
    return (main << 16) | (sub << 24)
