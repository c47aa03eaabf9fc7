"""pymavlink uploads the paper's square the way QGroundControl does (MISSION_ITEM_INT, frame 3,
degE7) to `blimp serve --localization truth` in the simulator's air currents and flies one lap:
the LOCAL_POSITION_NED the vehicle reports keeps to the square's edges (line following, issue
17: the old navigator steered at the next waypoint, bowed every leg out and overshot every
corner, 0.22 m mean on this square) and the lap takes no longer than the 47 s it used to."""

import math
import time

from gcs import e7, item, mav, ned_to_global

CORNERS = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
HEIGHT_M = 1.5
SPEED = 5  # simulated seconds per wall second


def distance_to_square_m(x, y):
    """Distance from (x, y) to the closed polyline through CORNERS, m."""
    best = math.inf
    for (ax, ay), (bx, by) in zip(CORNERS, CORNERS[1:] + CORNERS[:1]):
        dx, dy = bx - ax, by - ay
        t = max(0.0, min(1.0, ((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy)))
        best = min(best, math.hypot(x - ax - t * dx, y - ay - t * dy))
    return best


def square_plan(origin):
    """Takeoff, the four corners, the first corner again (closing the lap), land there."""
    def at(seq, command, north_m, east_m, alt_m, params=(0.0, 0.25, 0.0, float("nan"))):
        lat, lon = ned_to_global(origin, north_m, east_m)
        return item(seq, command, params=params, x=e7(lat), y=e7(lon), z=alt_m)

    items = [at(0, mav.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, HEIGHT_M, (0.0, 0.0, 0.0, float("nan")))]
    for n, e in CORNERS + CORNERS[:1]:
        items.append(at(len(items), mav.MAV_CMD_NAV_WAYPOINT, n, e, HEIGHT_M))
    n, e = CORNERS[0]
    items.append(at(len(items), mav.MAV_CMD_NAV_LAND, n, e, 0.0, (0.0, 0.0, 0.0, float("nan"))))
    return items


def test_the_square_is_flown_along_its_edges(serve):
    _, g = serve(speed=str(SPEED))
    origin_msg = g.wait("GPS_GLOBAL_ORIGIN", timeout=10)
    assert origin_msg is not None, "no GPS_GLOBAL_ORIGIN"
    origin = (origin_msg.latitude / 1e7, origin_msg.longitude / 1e7)
    items = square_plan(origin)
    ack, _ = g.upload(items)
    assert ack.type == mav.MAV_MISSION_ACCEPTED, (ack, g.statustexts())

    deadline = time.time() + 10
    while g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) != mav.MAV_RESULT_ACCEPTED:
        assert time.time() < deadline, f"arming refused: {g.statustexts()}"
        g.drain(0.5)
    assert g.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_ACCEPTED, g.statustexts()

    first, close = 1, len(CORNERS) + 1
    reached_ms = {}  # seq -> vehicle time of the last position before MISSION_ITEM_REACHED
    positions = []  # (time_boot_ms, x, y) after the first corner
    last_ms = None
    deadline = time.time() + 120 / SPEED
    while close not in reached_ms:
        assert time.time() < deadline, f"lap not closed; reached {sorted(reached_ms)}: {g.statustexts()}"
        msg = g.recv(0.2)
        if msg is None:
            continue
        if msg.get_type() == "LOCAL_POSITION_NED":
            last_ms = msg.time_boot_ms
            if first in reached_ms:
                positions.append((msg.time_boot_ms, msg.x, msg.y))
        elif msg.get_type() == "MISSION_ITEM_REACHED" and last_ms is not None:
            reached_ms.setdefault(msg.seq, last_ms)
    assert sorted(reached_ms) == list(range(close + 1)), f"reached {sorted(reached_ms)}"

    lap_s = (reached_ms[close] - reached_ms[first]) / 1000
    assert len(positions) >= 25 * lap_s, f"{len(positions)} positions in a {lap_s:.1f} s lap"
    off = [distance_to_square_m(x, y) for _, x, y in positions]
    mean_m = sum(off) / len(off)
    print(f"lap {lap_s:.1f} s, distance from the edges mean {mean_m:.3f} m, max {max(off):.3f} m")
    # Line following keeps to the edges; steering at the waypoints bows the legs out (0.22 m).
    assert mean_m <= 0.08, f"mean distance from the edges {mean_m:.3f} m (max {max(off):.3f} m)"
    assert max(off) <= 0.30, f"up to {max(off):.3f} m from the edges (mean {mean_m:.3f} m)"
    assert lap_s <= 47.0, f"lap {lap_s:.1f} s (mean distance {mean_m:.3f} m)"
