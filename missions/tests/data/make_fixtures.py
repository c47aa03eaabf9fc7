#!/usr/bin/env python3
"""Writes the mission-file fixtures in this folder (stdlib only, deterministic).

The good files follow what QGroundControl 4.x writes (docs/en/qgc-dev-guide/file_formats/plan.md)
and what Mission Planner / pymavlink write for QGC WPL 110; the malformed ones each break one
rule so the tests can check that the error names it. Run from anywhere:
    python3 missions/tests/data/make_fixtures.py
"""
import copy
import json
import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))
R = 6_371_008.8  # mean Earth radius, as missions::GeoOrigin
ORIGIN = (33.7771, -84.3980, 290.0)  # GeoOrigin::default(): lat, lon, floor AMSL


def to_global(n, e):
    lat = ORIGIN[0] + math.degrees(n / R)
    lon = ORIGIN[1] + math.degrees(e / (R * math.cos(math.radians(ORIGIN[0]))))
    return round(lat, 7), round(lon, 7)


def simple(command, frame, params, jump_id, alt=None):
    item = {
        "autoContinue": True,
        "command": command,
        "doJumpId": jump_id,
        "frame": frame,
        "params": params,
        "type": "SimpleItem",
    }
    if alt is not None:
        item.update({"AMSLAltAboveTerrain": None, "Altitude": alt, "AltitudeMode": 1})
    return item


def square_plan():
    lat0, lon0 = ORIGIN[0], ORIGIN[1]
    items = [simple(22, 3, [0, 0, 0, None, lat0, lon0, 1.8], 1, alt=1.8)]
    # The paper's square: 2 m x 2 m, counter-clockwise seen from above, 1.8 m, 0.25 m acceptance.
    for i, (n, e) in enumerate([(1, 1), (1, -1), (-1, -1), (-1, 1)]):
        lat, lon = to_global(n, e)
        items.append(simple(16, 3, [0, 0.25, 0, None, lat, lon, 1.8], i + 2, alt=1.8))
    items.append(simple(177, 2, [2, 1, 0, 0, 0, 0, 0], 6))  # back to the first corner, once more
    items.append(simple(20, 2, [0, 0, 0, 0, 0, 0, 0], 7))
    room = [to_global(n, e) for n, e in [(1.6, 1.6), (1.6, -1.6), (-1.6, -1.6), (-1.6, 1.6)]]
    pillar = to_global(0.0, 1.3)
    rally = to_global(-1.2, 0.0)
    return {
        "fileType": "Plan",
        "geoFence": {
            "circles": [
                {"circle": {"center": list(pillar), "radius": 0.2}, "inclusion": False, "version": 1}
            ],
            "polygons": [{"inclusion": True, "polygon": [list(p) for p in room], "version": 1}],
            "version": 2,
        },
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": 0.3,
            "firmwareType": 0,
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": 0.3,
            "items": items,
            "plannedHomePosition": [ORIGIN[0], ORIGIN[1], ORIGIN[2]],
            "vehicleType": 7,
            "version": 2,
        },
        "rallyPoints": {"points": [[rally[0], rally[1], 1.0]], "version": 2},
        "version": 1,
    }


def survey_plan():
    plan = square_plan()
    sub = []
    for j, (n, e) in enumerate([(-1, -1), (-1, 1), (0, 1), (0, -1)]):
        lat, lon = to_global(n, e)
        sub.append(simple(16, 3, [0, 0, 0, None, lat, lon, 1.5], j + 2, alt=1.5))
    sub.insert(1, simple(206, 2, [0.5, 0, 1, 0, 0, 0, 0], 3))  # DO_SET_CAM_TRIGG_DIST, as QGC adds
    for k, s in enumerate(sub):
        s["doJumpId"] = k + 2
    complex_item = {
        "TransectStyleComplexItem": {"Items": sub, "version": 1, "CameraTriggerInTurnAround": True},
        "angle": 0,
        "complexItemType": "survey",
        "entryLocation": 0,
        "flyAlternateTransects": False,
        "polygon": [list(to_global(n, e)) for n, e in [(-1, -1), (-1, 1), (1, 1), (1, -1)]],
        "type": "ComplexItem",
        "version": 5,
    }
    plan["mission"]["items"] = [plan["mission"]["items"][0], complex_item,
                                simple(20, 2, [0, 0, 0, 0, 0, 0, 0], 8)]
    return plan


def write(name, data):
    with open(os.path.join(HERE, name), "w") as f:
        if isinstance(data, str):
            f.write(data)
        else:
            json.dump(data, f, indent=4, sort_keys=True)
            f.write("\n")


def broken(mutate):
    p = square_plan()
    mutate(p)
    return p


def main():
    write("square.plan", square_plan())
    write("survey.plan", survey_plan())
    write("wrong_file_type.plan", broken(lambda p: p.update(fileType="GeoFence")))
    write("wrong_overall_version.plan", broken(lambda p: p.update(version=2)))
    write("wrong_mission_version.plan", broken(lambda p: p["mission"].update(version=1)))
    write("wrong_fence_version.plan", broken(lambda p: p["geoFence"].update(version=1)))
    write("without_mission.plan", broken(lambda p: p.pop("mission")))
    write("missing_params.plan", broken(lambda p: p["mission"]["items"][2].pop("params")))
    write("params_wrong_length.plan",
          broken(lambda p: p["mission"]["items"][1].update(params=[0, 0, 0, None, 33.7, -84.3])))
    write("bad_do_jump.plan", broken(lambda p: p["mission"]["items"][5]["params"].__setitem__(0, 42)))

    def no_items(p):
        s = survey_plan()
        s["mission"]["items"][1]["TransectStyleComplexItem"].pop("Items")
        p.clear()
        p.update(s)

    write("survey_missing_items.plan", broken(no_items))

    def structure_scan(p):
        p["mission"]["items"].insert(1, {"complexItemType": "StructureScan", "type": "ComplexItem",
                                         "version": 2, "polygon": []})

    write("structure_scan.plan", broken(structure_scan))
    write("not_json.plan", "QGC WPL 110 is not JSON {\n")

    # QGC WPL 110: home line at seq 0, comment and blank lines, tab separated.
    lines = ["QGC WPL 110", "# the paper's square, as Mission Planner would save it",
             "0\t1\t0\t16\t0\t0\t0\t0\t%.7f\t%.7f\t%.6f\t1" % ORIGIN,
             "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t1.8\t1"]
    for i, (n, e) in enumerate([(1, 1), (1, -1), (-1, -1), (-1, 1)]):
        lat, lon = to_global(n, e)
        lines.append("%d\t0\t3\t16\t0\t0.25\t0\tnan\t%.7f\t%.7f\t1.8\t1" % (i + 2, lat, lon))
    lines += ["", "# local NED corner, then two laps and home", "6\t0\t1\t16\t1.5\t0\t0\t0\t0.5\t-0.25\t-1.2\t1",
              "7\t0\t2\t177\t2\t1\t0\t0\t0\t0\t0\t1", "8\t0\t2\t20\t0\t0\t0\t0\t0\t0\t0\t1"]
    good = "\n".join(lines) + "\n"
    write("square.waypoints", good)
    write("wpl_bad_header.waypoints", good.replace("QGC WPL 110", "QGC WPL 100"))
    wl = good.split("\n")
    wl[4] = wl[4].rsplit("\t", 1)[0]  # 11 fields on line 5
    write("wpl_field_count.waypoints", "\n".join(wl))
    write("wpl_bad_number.waypoints", good.replace("\t0.25\t0\tnan\t", "\t0.25\t0\tabc\t", 1))
    write("wpl_bad_sequence.waypoints", good.replace("6\t0\t1\t16", "9\t0\t1\t16"))
    write("wpl_jump_home.waypoints", good.replace("7\t0\t2\t177\t2", "7\t0\t2\t177\t0"))


if __name__ == "__main__":
    main()
