"""The mission protocol the way QGroundControl speaks it (MISSION_COUNT, MISSION_REQUEST_INT,
MISSION_ITEM_INT with frame 3 and degE7 x/y, seq 0 the first real item, current=1 on seq 0),
for the mission, the fence and the rally points; download and compare field by field; fly a
square twice with DO_JUMP; and the plans survive a restart with the same --state-dir."""

import time

from gcs import diff_items, e7, item, mav, ned_to_global, opaque_id, px4_mode

NAN = float("nan")
HEIGHT_M = 1.5
CORNERS = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]


def origin_of(g):
    o = g.wait("GPS_GLOBAL_ORIGIN", timeout=10)
    assert o is not None, "GPS_GLOBAL_ORIGIN not sent"
    home = g.wait("HOME_POSITION", timeout=10)
    assert home is not None, "HOME_POSITION not sent"
    # Home is where the blimp sits on the floor at start: the origin of the room frame.
    assert abs(home.latitude - o.latitude) < 50 and abs(home.longitude - o.longitude) < 50, (home, o)
    return o.latitude / 1e7, o.longitude / 1e7


def square_mission(origin):
    """QGC-style: takeoff, four corners, DO_JUMP to the first corner once (two laps), land."""
    lat0, lon0 = origin
    items = [item(0, mav.MAV_CMD_NAV_TAKEOFF, params=(0.0, 0.0, 0.0, NAN), x=e7(lat0), y=e7(lon0), z=HEIGHT_M)]
    for n, e in CORNERS:
        lat, lon = ned_to_global(origin, n, e)
        items.append(item(len(items), mav.MAV_CMD_NAV_WAYPOINT, params=(0.0, 0.25, 0.0, NAN),
                          x=e7(lat), y=e7(lon), z=HEIGHT_M))
    # QGC sends DO_JUMP in MAV_FRAME_MISSION with x = y = 0; target is seq 1 (first corner).
    items.append(item(len(items), mav.MAV_CMD_DO_JUMP, frame=mav.MAV_FRAME_MISSION,
                      params=(1.0, 1.0, 0.0, 0.0)))
    items.append(item(len(items), mav.MAV_CMD_NAV_LAND, params=(0.0, 0.0, 0.0, NAN),
                      x=e7(lat0), y=e7(lon0), z=0.0))
    return items


def fence_polygon(origin, half_m=3.0):
    """An inclusion polygon of 4 vertices (NAV_FENCE_POLYGON_VERTEX_INCLUSION, param1 = 4),
    as QGroundControl sends it (frame 0, degE7, z = 0)."""
    pts = [(half_m, half_m), (half_m, -half_m), (-half_m, -half_m), (-half_m, half_m)]
    out = []
    for i, (n, e) in enumerate(pts):
        lat, lon = ned_to_global(origin, n, e)
        out.append(item(i, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, frame=mav.MAV_FRAME_GLOBAL,
                        params=(4.0, 0.0, 0.0, 0.0), x=e7(lat), y=e7(lon), z=0.0, current=0,
                        mission_type=mav.MAV_MISSION_TYPE_FENCE))
    return out


def rally_points(origin):
    out = []
    for i, (n, e) in enumerate([(0.5, 0.0), (-0.5, 0.5)]):
        lat, lon = ned_to_global(origin, n, e)
        out.append(item(i, mav.MAV_CMD_NAV_RALLY_POINT, params=(0.0, 0.0, 0.0, 0.0),
                        x=e7(lat), y=e7(lon), z=1.0, current=0,
                        mission_type=mav.MAV_MISSION_TYPE_RALLY))
    return out


def upload_ok(g, items, mission_type=mav.MAV_MISSION_TYPE_MISSION):
    ack, requested = g.upload(items, mission_type)
    assert ack.type == mav.MAV_MISSION_ACCEPTED, f"upload type {mission_type} refused: {ack}"
    assert ack.mission_type == mission_type, ack
    assert sorted(set(requested)) == list(range(len(items))), \
        f"the bridge ACKed before requesting every item: requested {requested}"
    new_id = opaque_id(ack)
    assert new_id != 0, "MISSION_ACK.opaque_id must carry the new plan's id (0 = unsupported)"
    return new_id


def download_equal(g, items, plan_id, mission_type=mav.MAV_MISSION_TYPE_MISSION):
    count, got = g.download(mission_type)
    assert count.count == len(items), f"MISSION_COUNT {count.count}, uploaded {len(items)}"
    assert opaque_id(count) == plan_id, \
        f"MISSION_COUNT.opaque_id {opaque_id(count)} != MISSION_ACK.opaque_id {plan_id}"
    diffs = diff_items(items, got)
    assert not diffs, "download differs from upload:\n" + "\n".join(diffs)


def test_upload_download_mission_fence_rally_and_restart(serve, tmp_path):
    state = tmp_path / "state-plans"
    bridge, g = serve(state=state)
    origin = origin_of(g)

    mission = square_mission(origin)
    fence = fence_polygon(origin)
    rally = rally_points(origin)
    ids = {}
    for t, items in ((mav.MAV_MISSION_TYPE_MISSION, mission), (mav.MAV_MISSION_TYPE_FENCE, fence),
                     (mav.MAV_MISSION_TYPE_RALLY, rally)):
        ids[t] = upload_ok(g, items, t)
    assert len(set(ids.values())) == 3, ids
    # Each type downloads as uploaded (and uploading one type left the others alone).
    for t, items in ((mav.MAV_MISSION_TYPE_MISSION, mission), (mav.MAV_MISSION_TYPE_FENCE, fence),
                     (mav.MAV_MISSION_TYPE_RALLY, rally)):
        download_equal(g, items, ids[t], t)

    cur = g.wait("MISSION_CURRENT", timeout=5, cond=lambda c: c.total == len(mission))
    assert cur is not None, "MISSION_CURRENT with the new total not sent"
    want = (ids[mav.MAV_MISSION_TYPE_MISSION], ids[mav.MAV_MISSION_TYPE_FENCE], ids[mav.MAV_MISSION_TYPE_RALLY])
    assert opaque_id(cur) == want, f"MISSION_CURRENT (mission_id, fence_id, rally_points_id) {opaque_id(cur)}, want {want}"

    g.close()
    assert bridge.stop() == 0
    _, g2 = serve(state=state)
    for t, items in ((mav.MAV_MISSION_TYPE_MISSION, mission), (mav.MAV_MISSION_TYPE_FENCE, fence),
                     (mav.MAV_MISSION_TYPE_RALLY, rally)):
        download_equal(g2, items, ids[t], t)


def test_failed_upload_keeps_old_plan(serve):
    _, g = serve()
    origin = origin_of(g)
    mission = square_mission(origin)
    opaque = upload_ok(g, mission)
    bad = square_mission(origin)
    bad[2]["frame"] = 8  # MAV_FRAME_BODY_NED: not a mission frame
    ack, _ = g.upload(bad)
    assert ack.type == mav.MAV_MISSION_UNSUPPORTED_FRAME, ack
    download_equal(g, mission, opaque)


def test_fly_two_laps_with_do_jump(serve):
    _, g = serve()
    origin = origin_of(g)
    mission = square_mission(origin)
    opaque = upload_ok(g, mission)

    g.drain(1.0)  # localization settles
    mark = g.mark()
    result = g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert result == mav.MAV_RESULT_ACCEPTED, g.statustexts(mark)
    result = g.command(mav.MAV_CMD_MISSION_START, 0, 0)
    assert result == mav.MAV_RESULT_ACCEPTED, g.statustexts(mark)

    reached = []
    auto_heartbeats = 0
    current_seqs = []
    mission_states = set()
    deadline = time.time() + 150
    done = False
    while time.time() < deadline and not done:
        msg = g.recv(0.5)
        if msg is None:
            continue
        t = msg.get_type()
        if t == "MISSION_ITEM_REACHED":
            reached.append(msg.seq)
        elif t == "HEARTBEAT" and msg.get_srcComponent() == 1 and 0 < len(reached) and 6 not in reached:
            # In flight, executing the mission: PX4 AUTO / MISSION, armed, custom mode enabled.
            assert msg.custom_mode == px4_mode(4, 4), f"custom_mode 0x{msg.custom_mode:08x} while flying the mission"
            assert msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
            auto_heartbeats += 1
        elif t == "MISSION_CURRENT":
            assert msg.total == len(mission), msg
            assert opaque_id(msg)[0] == opaque, (opaque_id(msg), opaque)
            if not current_seqs or current_seqs[-1] != msg.seq:
                current_seqs.append(msg.seq)
            mission_states.add(msg.mission_state)
        elif t == "HEARTBEAT" and 6 in reached and msg.get_srcComponent() == 1:
            done = not (msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    texts = g.statustexts(mark)
    lap = [1, 2, 3, 4]
    without_jump = [0, *lap, *lap, 6]
    with_jump = [0, *lap, 5, *lap, 6]
    assert reached in (without_jump, with_jump), \
        f"MISSION_ITEM_REACHED order {reached}, expected two laps {without_jump}; texts: {texts[-10:]}"
    assert done, "not landed and disarmed after the mission"
    assert auto_heartbeats >= 3, f"only {auto_heartbeats} heartbeats seen in flight"
    # MISSION_CURRENT walked through both laps and ended past the last item (complete).
    laps_seen = [s for s in current_seqs if s in lap]
    assert laps_seen[:8] == [*lap, *lap], f"MISSION_CURRENT seqs {current_seqs}"
    assert mav.MISSION_STATE_ACTIVE in mission_states, mission_states
    last = g.wait("MISSION_CURRENT", timeout=5)
    assert last is not None and last.mission_state == mav.MISSION_STATE_COMPLETE, last
