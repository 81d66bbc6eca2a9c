"""Opens a zima recording with the Python `mcap` reader and `mcap-ros2-support`'s decoder and
prints per-topic message counts plus a few decoded values as JSON.

usage: python read_recording.py FILE.mcap
"""
import json
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

counts = Counter()
first = {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        counts[channel.topic] += 1
        if channel.topic not in first:
            if channel.topic == "/joint_states":
                first[channel.topic] = list(decoded.position)
            elif channel.topic == "/joint_command":
                first[channel.topic] = list(decoded.points[0].positions)
            elif channel.topic.endswith("/image_raw"):
                first[channel.topic] = [decoded.width, decoded.height, decoded.encoding]
            elif channel.topic in ("/zima/timing", "/instruction"):
                first[channel.topic] = decoded.data
print(json.dumps({"counts": counts, "first": first}))
