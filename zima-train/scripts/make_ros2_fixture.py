#!/usr/bin/env python3
"""Writes zima-train/tests/fixtures/ros2_small.mcap with the Python `mcap-ros2-support` writer.

Content (zima's ROS 2 conventions, see zima-train/src/data/mod.rs); the Rust test
`tests/mcap_ros2.rs` checks every value below exactly, so change both together.

- metadata record `zima`: {"embodiment": "test_arm", "dataset": "ros2_small"}
- 2 episodes e = 0, 1: start = T0 + e * 10 s, end = start + 2 s, markers on `/episode`
  (std_msgs/msg/String JSON {"event": "begin"/"end", "episode": "ep<e>", "embodiment": "test_arm"})
- `/joint_states` (sensor_msgs/msg/JointState) at 10 Hz, k = 0..19, t = start + k * 100 ms:
  names j1..j3, position[j] = e + 0.01 k + 0.1 j, velocity[j] = 0.5 j - 0.01 k, no effort
- `/action` (std_msgs/msg/Float64MultiArray) at the same times: data[j] = e + 0.01 (k + 1) + 0.1 j,
  layout dim [{label "joints", size 3, stride 3}]
- `/front/image_raw` (sensor_msgs/msg/Image rgb8 16x16) at 5 Hz, f = 0..9, t = start + f * 200 ms:
  pixel (x, y) = ((16 x + f) % 256, (16 y + 40 e) % 256, (x + y + 10 f) % 256)
- `/wrist/image_raw/compressed` (sensor_msgs/msg/CompressedImage PNG 16x16) at t = start + f * 200 ms + 100 ms:
  pixel (x, y) = (255 - 16 x, (25 f + e) % 256, (8 y) % 256)
- `/instruction` (std_msgs/msg/String): ep0 "pick up the red block" at +0 s, "place it in the bin" at +1 s;
  ep1 "open the drawer" at +0 s, "close the drawer" at +1.2 s

Usage: python make_ros2_fixture.py [OUT]   (needs `pip install mcap mcap-ros2-support`)
"""
import json
import struct
import sys
import zlib
from pathlib import Path

from mcap_ros2.writer import Writer

T0 = 1_700_000_000 * 1_000_000_000
SEC = 1_000_000_000
MS = 1_000_000
W = H = 16

TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
SEP = "=" * 80 + "\n"


def with_header(body):
    return f"{body}{SEP}MSG: std_msgs/Header\n{HEADER}{SEP}MSG: builtin_interfaces/Time\n{TIME}"


IMAGE = with_header("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                    "uint8 is_bigendian\nuint32 step\nuint8[] data\n")
COMPRESSED = with_header("std_msgs/Header header\nstring format\nuint8[] data\n")
JOINT_STATE = with_header("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                          "float64[] velocity\nfloat64[] effort\n")
FLOAT64_MULTI = (f"MultiArrayLayout layout\nfloat64[] data\n{SEP}MSG: std_msgs/MultiArrayLayout\n"
                 f"MultiArrayDimension[] dim\nuint32 data_offset\n{SEP}MSG: std_msgs/MultiArrayDimension\n"
                 "string label\nuint32 size\nuint32 stride\n")
STRING = "string data\n"


def png(rgb_rows):
    """A minimal 8-bit RGB PNG (filter 0 on every row)."""
    raw = b"".join(b"\x00" + bytes(row) for row in rgb_rows)

    def chunk(kind, data):
        c = struct.pack(">I", len(data)) + kind + data
        return c + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")


def front_pixels(e, f):
    out = bytearray()
    for y in range(H):
        for x in range(W):
            out += bytes([(16 * x + f) % 256, (16 * y + 40 * e) % 256, (x + y + 10 * f) % 256])
    return bytes(out)


def wrist_rows(e, f):
    return [[v for x in range(W) for v in (255 - 16 * x, (25 * f + e) % 256, (8 * y) % 256)] for y in range(H)]


def header(t, frame):
    return {"stamp": {"sec": t // SEC, "nanosec": t % SEC}, "frame_id": frame}


INSTRUCTIONS = {0: [(0, "pick up the red block"), (1000 * MS, "place it in the bin")],
                1: [(0, "open the drawer"), (1200 * MS, "close the drawer")]}


def main():
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent.parent / "tests/fixtures/ros2_small.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as fh:
        w = Writer(fh, chunk_size=4096)
        s_img = w.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        s_cmp = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED)
        s_js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
        s_act = w.register_msgdef("std_msgs/msg/Float64MultiArray", FLOAT64_MULTI)
        s_str = w.register_msgdef("std_msgs/msg/String", STRING)
        w.add_metadata("zima", {"embodiment": "test_arm", "dataset": "ros2_small"})
        for e in range(2):
            start = T0 + e * 10 * SEC
            events = []  # (t, order, topic, schema, msg)
            events.append((start, 0, "/episode", s_str,
                           {"data": json.dumps({"event": "begin", "episode": f"ep{e}", "embodiment": "test_arm"})}))
            for dt, text in INSTRUCTIONS[e]:
                events.append((start + dt, 1, "/instruction", s_str, {"data": text}))
            for k in range(20):
                t = start + k * 100 * MS
                events.append((t, 2, "/joint_states", s_js, {
                    "header": header(t, "base"), "name": ["j1", "j2", "j3"],
                    "position": [e + 0.01 * k + 0.1 * j for j in range(3)],
                    "velocity": [0.5 * j - 0.01 * k for j in range(3)], "effort": []}))
                events.append((t, 3, "/action", s_act, {
                    "layout": {"dim": [{"label": "joints", "size": 3, "stride": 3}], "data_offset": 0},
                    "data": [e + 0.01 * (k + 1) + 0.1 * j for j in range(3)]}))
            for f in range(10):
                t = start + f * 200 * MS
                events.append((t, 4, "/front/image_raw", s_img, {
                    "header": header(t, "front"), "height": H, "width": W, "encoding": "rgb8",
                    "is_bigendian": 0, "step": 3 * W, "data": front_pixels(e, f)}))
                t2 = t + 100 * MS
                events.append((t2, 5, "/wrist/image_raw/compressed", s_cmp, {
                    "header": header(t2, "wrist"), "format": "png", "data": png(wrist_rows(e, f))}))
            events.append((start + 2 * SEC, 9, "/episode", s_str,
                           {"data": json.dumps({"event": "end", "episode": f"ep{e}"})}))
            events.sort(key=lambda ev: (ev[0], ev[1]))
            for seq, (t, _, topic, schema, msg) in enumerate(events):
                w.write_message(topic, schema, msg, log_time=t, publish_time=t, sequence=seq)
        w.finish()
    print(f"wrote {out} ({out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
