"""MAVSDK (the PyPI `mavsdk` native binding, in-process, no mavsdk_server) flies the blimp:
connect, upload a mission with MissionRaw, download it back, arm, start it, and read the
flight mode (Mission) and the mission progress."""

import math
import time

import pytest

from conftest import free_udp_port
from gcs import ned_to_global

mavsdk = pytest.importorskip("mavsdk", reason="pip install mavsdk==4.1.0 (tests/python/requirements.txt)")
from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem, MissionRaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

FRAME_GLOBAL_RELATIVE_ALT_INT = 6
NAV_WAYPOINT, NAV_LAND, NAV_TAKEOFF = 16, 21, 22


def wait_for(pred, timeout, what):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def mission_items(origin, height_m=1.5):
    lat0, lon0 = origin

    def at(seq, command, n, e, z, params=(0.0, 0.0, 0.0, float("nan"))):
        lat, lon = ned_to_global(origin, n, e)
        return MissionItem(seq=seq, frame=FRAME_GLOBAL_RELATIVE_ALT_INT, command=command,
                           current=int(seq == 0), autocontinue=1, param1=params[0],
                           param2=params[1], param3=params[2], param4=params[3],
                           x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=z, mission_type=0)

    return [
        at(0, NAV_TAKEOFF, 0.0, 0.0, height_m),
        at(1, NAV_WAYPOINT, 1.0, 1.0, height_m, (0.0, 0.25, 0.0, float("nan"))),
        at(2, NAV_WAYPOINT, 1.0, -1.0, height_m, (0.0, 0.25, 0.0, float("nan"))),
        at(3, NAV_WAYPOINT, -1.0, -1.0, height_m, (0.0, 0.25, 0.0, float("nan"))),
        at(4, NAV_LAND, 0.0, 0.0, 0.0),
    ]


def same(a, b):
    if isinstance(a, float) or isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return abs(a - b) <= 1e-6 * max(1.0, abs(a))
    return a == b


FIELDS = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3",
          "param4", "x", "y", "z", "mission_type")


@pytest.fixture
def sdk():
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    instance = Mavsdk(config)
    yield instance
    instance.destroy()
    config.destroy()


def test_mavsdk_mission_raw_upload_download_start(bridge_factory, tmp_path, sdk):
    port = free_udp_port()
    # MAVSDK binds the port before the bridge (and its sending socket) starts.
    result = sdk.add_any_connection(f"udpin://0.0.0.0:{port}")
    assert result == ConnectionResult.SUCCESS, result
    # Speed 2: MAVSDK's own timeouts are wall-clock; keep the simulated clock close to it.
    bridge_factory("serve", "--speed", "2", "--mavlink", f"udpout:127.0.0.1:{port}",
                   "--state-dir", str(tmp_path / "state"), "-q")
    system = sdk.first_autopilot(10.0)
    assert system is not None, "MAVSDK found no autopilot (HEARTBEAT from component 1) in 10 s"
    wait_for(system.is_connected, 5, "is_connected")

    telemetry = Telemetry(system)
    home = wait_for(lambda: (lambda h: h if h.latitude_deg and not math.isnan(h.latitude_deg) else None)(
        telemetry.home()), 10, "home position")
    origin = (home.latitude_deg, home.longitude_deg)

    mission_raw = MissionRaw(system)
    items = mission_items(origin)
    mission_raw.upload_mission(items)  # raises MissionRawError unless SUCCESS
    got = mission_raw.download_mission()
    assert len(got) == len(items), [str(i) for i in got]
    diffs = [f"seq {a.seq} {f}: uploaded {getattr(a, f)!r}, downloaded {getattr(b, f)!r}"
             for a, b in zip(items, got) for f in FIELDS if not same(getattr(a, f), getattr(b, f))]
    assert not diffs, "\n".join(diffs)

    time.sleep(1.0)  # localization settles
    Action(system).arm()
    wait_for(telemetry.armed, 5, "armed in telemetry")
    mission_raw.start_mission()
    wait_for(lambda: telemetry.flight_mode() == FlightMode.MISSION, 5,
             f"flight mode MISSION (now {telemetry.flight_mode()!r})")
    progress = wait_for(lambda: (lambda p: p if p.current >= 2 else None)(mission_raw.mission_progress()),
                        90, "mission progress to item 2")
    assert progress.total == len(items), str(progress)
    assert telemetry.flight_mode() == FlightMode.MISSION


def test_mavsdk_mission_plugin_every_field_it_generates(bridge_factory, tmp_path, sdk):
    """The mission plugin (not MissionRaw) with every MissionItem field a blimp can fly:
    takeoff and land actions, speed (DO_CHANGE_SPEED), loiter time (NAV_DELAY), yaw,
    acceptance radius, fly-through or stop; uploaded, read back, flown to the end. Gimbal and
    camera items, which this vehicle has nothing to do with, are refused (the upload fails,
    the stored mission stays)."""
    from mavsdk.plugins.mission import Mission, MissionError, MissionPlan
    from mavsdk.plugins.mission import MissionItem as Item

    port = free_udp_port()
    assert sdk.add_any_connection(f"udpin://0.0.0.0:{port}") == ConnectionResult.SUCCESS
    bridge_factory("serve", "--speed", "2", "--mavlink", f"udpout:127.0.0.1:{port}",
                   "--state-dir", str(tmp_path / "state"), "-q")
    system = sdk.first_autopilot(10.0)
    assert system is not None
    wait_for(system.is_connected, 5, "is_connected")
    telemetry = Telemetry(system)
    home = wait_for(lambda: (lambda h: h if h.latitude_deg and not math.isnan(h.latitude_deg) else None)(
        telemetry.home()), 10, "home position")
    origin = (home.latitude_deg, home.longitude_deg)

    def at(n, e, alt, **fields):
        lat, lon = ned_to_global(origin, n, e)
        return Item(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=alt, **fields)

    nan = float("nan")
    items = [
        at(0.0, 0.0, 1.2, vehicle_action=Item.VehicleAction.TAKEOFF, is_fly_through=False),
        at(1.0, 0.0, 1.2, speed_m_s=0.4, is_fly_through=False, acceptance_radius_m=0.3,
           yaw_deg=90.0, loiter_time_s=2.0),
        at(1.0, 1.0, 1.3, is_fly_through=True, acceptance_radius_m=0.25, yaw_deg=nan),
        at(0.0, 1.0, 0.0, vehicle_action=Item.VehicleAction.LAND, is_fly_through=False),
    ]
    mission = Mission(system)
    mission.upload_mission(MissionPlan(items))
    got = mission.download_mission().mission_items
    assert len(got) == len(items), [str(i) for i in got]
    for i, (a, b) in enumerate(zip(items, got)):
        assert abs(a.latitude_deg - b.latitude_deg) < 1e-7 and abs(a.longitude_deg - b.longitude_deg) < 1e-7, i
        assert abs(a.relative_altitude_m - b.relative_altitude_m) < 1e-4, i
        assert b.vehicle_action == a.vehicle_action, (i, b.vehicle_action)
        assert b.is_fly_through == a.is_fly_through, (i, b.is_fly_through)
    assert abs(got[1].speed_m_s - 0.4) < 1e-6, got[1].speed_m_s
    assert abs(got[1].loiter_time_s - 2.0) < 1e-6, got[1].loiter_time_s
    assert abs(got[1].yaw_deg - 90.0) < 1e-4 and abs(got[1].acceptance_radius_m - 0.3) < 1e-6

    # Refused, whole, with the item named; the stored mission stays.
    for extra in (dict(gimbal_pitch_deg=-30.0, gimbal_yaw_deg=0.0),
                  dict(camera_action=Item.CameraAction.TAKE_PHOTO)):
        bad = items[:2] + [at(1.0, 1.0, 1.3, **extra)] + items[3:]
        with pytest.raises(MissionError):
            mission.upload_mission(MissionPlan(bad))
    assert len(mission.download_mission().mission_items) == len(items)

    time.sleep(1.0)
    Action(system).arm()
    wait_for(telemetry.armed, 5, "armed")
    mission.start_mission()
    wait_for(lambda: telemetry.flight_mode() == FlightMode.MISSION, 5, "flight mode MISSION")
    wait_for(mission.is_mission_finished, 120, "mission finished")
    wait_for(lambda: not telemetry.armed(), 60, "landed and disarmed")
    pos = telemetry.position()
    lat, lon = ned_to_global(origin, 0.0, 1.0)
    north = (pos.latitude_deg - lat) * 111_320.0
    east = (pos.longitude_deg - lon) * 111_320.0 * math.cos(math.radians(lat))
    assert math.hypot(north, east) < 0.4, f"landed {math.hypot(north, east):.2f} m from the land item"
