#!/usr/bin/env python3
"""Writes the seed corpus under fuzz/corpus/<target>/seed-*. Run from fuzz/: python3 make_seeds.py"""
import os
import shutil
import struct

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CRC_EXTRA = {0: 50, 11: 89, 20: 214, 21: 159, 23: 168, 43: 132, 44: 221, 47: 153, 51: 196, 73: 38, 76: 152}


def x25(data, crc=0xFFFF):
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def v2(msgid, payload, seq=0, sys=255, comp=190):
    while len(payload) > 1 and payload[-1] == 0:
        payload = payload[:-1]
    hdr = bytes([0xFD, len(payload), 0, 0, seq, sys, comp]) + struct.pack("<I", msgid)[:3]
    crc = x25(hdr[1:] + payload)
    crc = x25(bytes([CRC_EXTRA[msgid]]), crc)
    return hdr + payload + struct.pack("<H", crc)


def v1(msgid, payload, seq=0, sys=255, comp=190):
    hdr = bytes([0xFE, len(payload), seq, sys, comp, msgid])
    crc = x25(hdr[1:] + payload)
    crc = x25(bytes([CRC_EXTRA[msgid]]), crc)
    return hdr + payload + struct.pack("<H", crc)


HEARTBEAT_GCS = struct.pack("<IBBBBB", 0, 6, 8, 0, 0, 3)
ARM = struct.pack("<7fHBBB", 1, 0, 0, 0, 0, 0, 0, 400, 1, 1, 0)
TAKEOFF = struct.pack("<7fHBBB", 0, 0, 0, 0, 0, 0, 1.5, 22, 1, 1, 0)
PARAM_LIST = struct.pack("<BB", 1, 1)
REQ_LIST = struct.pack("<BBB", 1, 1, 0)
COUNT2 = struct.pack("<HBBB", 2, 1, 1, 0)


def item_int(seq, cmd=16, z=1.0):
    return struct.pack("<4fiifHHBBBBBB", 0, 0, 0, 0, 473977000 + seq * 10, 85455000, z, seq, cmd, 1, 1, 3, 0, 1, 0)


def req_int(seq):
    return struct.pack("<HBBB", seq, 1, 1, 0)


ACK = struct.pack("<BBBB", 255, 190, 0, 0)


def write(target, name, data):
    d = os.path.join(HERE, "corpus", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "seed-" + name), "wb") as f:
        f.write(data)


# frame_decoder: first byte is the chunk pattern, then a stream.
stream = v2(0, HEARTBEAT_GCS) + v1(0, HEARTBEAT_GCS, 1) + v2(76, ARM, 2) + b"\x00garbage\xfd\x05" + v2(21, PARAM_LIST, 3)
write("frame_decoder", "mixed", bytes([3]) + stream)
write("frame_decoder", "mission", bytes([17]) + v2(44, COUNT2) + v2(73, item_int(0)) + v2(73, item_int(1)) + v2(47, ACK))
write("frame_decoder", "signed-flag", bytes([1]) + bytes([0xFD, 9, 1, 0, 0, 1, 1, 0, 0, 0]) + HEARTBEAT_GCS + bytes(15))


# Protocol scripts (see fuzz_targets/common.rs): per op: time step (10 ms units), op byte,
# then for a message: sys, comp, id index, payload length, payload; then a drain byte.
def msg(ids, msgid, payload, dt=10, op=0, sys=255, comp=190, drain=True):
    tail = b"\x00" if drain else b""  # the vehicle target reads a drain byte after each op
    return bytes([dt, op, sys, comp, ids.index(msgid), len(payload)]) + payload + tail


GCS_IDS = [0, 11, 20, 21, 23, 37, 38, 39, 40, 41, 43, 44, 45, 47, 51, 66, 69, 70, 73, 75, 76, 82, 84, 86, 256]
MISSION_IDS = [37, 38, 39, 40, 41, 43, 44, 45, 47, 51, 73]
step = bytes([2, 5, 7, 0, 0, 0, 0, 50, 0])  # dt 20 ms, step, flags: valid pose, laser, gondola
persist = bytes([1, 7, 1, 0])
timeout = bytes([30, 4, 0])

upload = msg(GCS_IDS, 44, COUNT2) + msg(GCS_IDS, 73, item_int(0)) + msg(GCS_IDS, 73, item_int(1)) + persist + step
write("vehicle_messages", "arm-takeoff", msg(GCS_IDS, 0, HEARTBEAT_GCS) + step + msg(GCS_IDS, 76, ARM) + step + msg(GCS_IDS, 76, TAKEOFF) + step * 5)
write("vehicle_messages", "upload", msg(GCS_IDS, 0, HEARTBEAT_GCS) + step + upload + step)
write("vehicle_messages", "params", step + msg(GCS_IDS, 21, PARAM_LIST) + timeout * 4 + step)

mupload = msg(MISSION_IDS, 44, COUNT2, op=1, drain=False) + msg(MISSION_IDS, 73, item_int(0), op=1, drain=False) + msg(MISSION_IDS, 73, item_int(1), op=1, drain=False)
write("mission_server", "upload", mupload)
write("mission_server", "download", mupload + msg(MISSION_IDS, 43, REQ_LIST, op=1, drain=False) + msg(MISSION_IDS, 51, req_int(0), op=1, drain=False) + msg(MISSION_IDS, 51, req_int(1), op=1, drain=False) + msg(MISSION_IDS, 47, ACK, op=1, drain=False))
write("mission_server", "timeouts", msg(MISSION_IDS, 44, COUNT2, op=1, drain=False) + bytes([100, 0]) * 7)

for name in ["square.plan", "square.waypoints", "survey.plan", "structure_scan.plan", "bad_do_jump.plan", "wpl_jump_home.waypoints"]:
    with open(os.path.join(ROOT, "missions", "tests", "data", name), "rb") as f:
        write("plan_files", name, f.read())

write("poses_csv", "ok.csv", b"file,timestamp,x,y,z,yaw,roll,pitch,session\n"
      b"000000.png,0.000000,0.10000,-0.20000,-1.00000,0.100000,0.000000,0.000000,0\n"
      b"000001.png,0.050000,0.20000,-0.20000,-1.10000,0.200000,0.010000,-0.010000,0\n")
write("poses_csv", "dup.csv", b"file,timestamp,x,y,z,yaw,roll,pitch,session\n"
      b"a.png,0,0,0,0,0,0,0,1\na.png,1,1,1,1,1,1,1,1\n")

write("config_file", "full.toml", b"""[vehicle]
system_id = 1
component_id = 1

[vehicle.origin]
lat_deg = 47.3977
lon_deg = 8.5456
alt_amsl_m = 488.0

[settings]
pose_rate_hz = 30.0

[security]
allow_unsigned_loopback = true
""")
write("config_file", "empty.toml", b"")
