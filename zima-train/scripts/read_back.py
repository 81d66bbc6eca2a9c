#!/usr/bin/env python3
"""Reads an MCAP file written by zima's EpisodeWriter with the Python `mcap` reader and the
`mcap_ros2` CDR decoder, and validates it.

    read_back.py FILE.mcap [EXPECT.json]

Checks: header profile `ros2`, every channel `cdr` with a `ros2msg` schema, every message decodes.
With EXPECT.json (written by the Rust test `tests/mcap_ros2.rs::writer_output_reads_in_python`),
every decoded message must equal the expectation exactly (same order by (log_time, topic),
same fields; images compared by size, length, byte sum and first bytes), and the metadata
records must match. Prints a JSON summary; exits 1 on any mismatch, 2 on usage errors.
"""
import json
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def stamp_ns(h):
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


def fields(schema_name, m):
    if schema_name == "sensor_msgs/msg/JointState":
        return {"name": list(m.name), "position": list(m.position), "velocity": list(m.velocity),
                "effort": list(m.effort), "stamp_ns": stamp_ns(m.header), "frame_id": m.header.frame_id}
    if schema_name == "std_msgs/msg/Float64MultiArray":
        return {"data": list(m.data), "dim": [[d.label, d.size, d.stride] for d in m.layout.dim],
                "data_offset": m.layout.data_offset}
    if schema_name == "std_msgs/msg/String":
        return {"data": m.data}
    if schema_name == "sensor_msgs/msg/Image":
        data = bytes(m.data)
        return {"height": m.height, "width": m.width, "encoding": m.encoding, "step": m.step,
                "data_len": len(data), "data_sum": sum(data), "data_head": list(data[:12]),
                "stamp_ns": stamp_ns(m.header)}
    if schema_name == "sensor_msgs/msg/CompressedImage":
        data = bytes(m.data)
        return {"format": m.format, "data_len": len(data), "data_sum": sum(data),
                "data_head": list(data[:8]), "stamp_ns": stamp_ns(m.header)}
    if schema_name == "trajectory_msgs/msg/JointTrajectoryPoint":
        return {"positions": list(m.positions)}
    raise ValueError(f"unexpected schema {schema_name}")


def main():
    if len(sys.argv) not in (2, 3):
        print(__doc__, file=sys.stderr)
        return 2
    problems = []
    got = []
    with open(sys.argv[1], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        if header.profile != "ros2":
            problems.append(f"header profile is {header.profile!r}, expected 'ros2'")
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            if channel.message_encoding != "cdr":
                problems.append(f"{channel.topic}: message encoding {channel.message_encoding!r}")
            if schema.encoding != "ros2msg":
                problems.append(f"{channel.topic}: schema encoding {schema.encoding!r}")
            got.append({"topic": channel.topic, "log_time": message.log_time, "type": schema.name,
                        "fields": fields(schema.name, decoded)})
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    got.sort(key=lambda m: (m["log_time"], m["topic"]))
    counts = {}
    for m in got:
        counts[m["topic"]] = counts.get(m["topic"], 0) + 1
    if len(sys.argv) == 3:
        with open(sys.argv[2]) as f:
            expect = json.load(f)
        want = sorted(expect["messages"], key=lambda m: (m["log_time"], m["topic"]))
        if len(want) != len(got):
            problems.append(f"{len(got)} messages decoded, {len(want)} expected")
        for i, (w, g) in enumerate(zip(want, got)):
            if w != g:
                problems.append(f"message {i}: expected {json.dumps(w)[:300]}, got {json.dumps(g)[:300]}")
                if len(problems) > 10:
                    break
        if expect.get("metadata", {}) != metadata:
            problems.append(f"metadata: expected {expect.get('metadata')}, got {metadata}")
    print(json.dumps({"file": sys.argv[1], "messages": len(got), "counts": counts,
                      "metadata": metadata, "problems": problems}, indent=1))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
