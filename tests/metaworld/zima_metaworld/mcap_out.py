"""MCAP episodes in zima's ROS 2 conventions (``zima-train/src/data/mod.rs``), written with
``mcap-ros2-support``.

Per file: one MCAP metadata record ``zima`` (embodiment, dataset, task, cameras, settings);
per episode: ``/episode`` begin/end markers (``std_msgs/msg/String`` JSON), one
``/instruction`` at the episode's start, ``/joint_states`` (``sensor_msgs/msg/JointState``,
names = the embodiment's state names) and ``/action`` (``std_msgs/msg/Float64MultiArray``, the
native absolute action) at every control step, ``/metaworld/env_action``
(``Float64MultiArray``, Meta-World's raw 4-D delta action, for reference; zima ignores it) and
``/<role>/image_raw/compressed`` (``sensor_msgs/msg/CompressedImage`` PNG, ``frame_id`` = the
Meta-World camera name) every ``frame_every`` steps. All times are log times in ns.
"""

import json
import struct
import zlib

from mcap_ros2.writer import Writer

SEP = "=" * 80 + "\n"
TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"


def _with_header(body):
    return f"{body}{SEP}MSG: std_msgs/Header\n{HEADER}{SEP}MSG: builtin_interfaces/Time\n{TIME}"


COMPRESSED = _with_header("std_msgs/Header header\nstring format\nuint8[] data\n")
JOINT_STATE = _with_header("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                           "float64[] velocity\nfloat64[] effort\n")
FLOAT64_MULTI = (f"MultiArrayLayout layout\nfloat64[] data\n{SEP}MSG: std_msgs/MultiArrayLayout\n"
                 f"MultiArrayDimension[] dim\nuint32 data_offset\n{SEP}MSG: std_msgs/MultiArrayDimension\n"
                 "string label\nuint32 size\nuint32 stride\n")
STRING = "string data\n"

STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_distance"]
SEC = 1_000_000_000


def png(rgb):
    """An 8-bit RGB PNG of a ``uint8 [H, W, 3]`` array (filter 0 on every row)."""
    h, w = rgb.shape[0], rgb.shape[1]
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(kind, data):
        c = struct.pack(">I", len(data)) + kind + data
        return c + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def _header(t, frame):
    return {"stamp": {"sec": t // SEC, "nanosec": t % SEC}, "frame_id": frame}


def _array(values, label):
    values = [float(v) for v in values]
    return {"layout": {"dim": [{"label": label, "size": len(values), "stride": len(values)}], "data_offset": 0},
            "data": values}


class EpisodeFile:
    """Writes episodes into one MCAP file (use as a context manager; the file is complete after
    :meth:`finish`)."""

    def __init__(self, fh, metadata):
        self._w = Writer(fh)
        self._s_cmp = self._w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED)
        self._s_js = self._w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
        self._s_arr = self._w.register_msgdef("std_msgs/msg/Float64MultiArray", FLOAT64_MULTI)
        self._s_str = self._w.register_msgdef("std_msgs/msg/String", STRING)
        self._w.add_metadata("zima", {k: str(v) for k, v in metadata.items()})
        self._seq = 0
        self._embodiment = metadata.get("embodiment", "")

    def _write(self, topic, schema, msg, t):
        self._w.write_message(topic, schema, msg, log_time=t, publish_time=t, sequence=self._seq)
        self._seq += 1

    def begin(self, episode, t):
        self._write("/episode", self._s_str,
                    {"data": json.dumps({"event": "begin", "episode": episode, "embodiment": self._embodiment})}, t)

    def end(self, episode, t):
        self._write("/episode", self._s_str, {"data": json.dumps({"event": "end", "episode": episode})}, t)

    def instruction(self, text, t):
        self._write("/instruction", self._s_str, {"data": text}, t)

    def state(self, values, t):
        self._write("/joint_states", self._s_js, {"header": _header(t, "world"), "name": STATE_NAMES,
                                                   "position": [float(v) for v in values], "velocity": [], "effort": []}, t)

    def action(self, native, env_action, t):
        self._write("/action", self._s_arr, _array(native, "target_xyz_gripper"), t)
        self._write("/metaworld/env_action", self._s_arr, _array(env_action, "metaworld_delta"), t)

    def image(self, role, camera, rgb, t):
        self._write(f"/{role}/image_raw/compressed", self._s_cmp,
                    {"header": _header(t, camera), "format": "png", "data": png(rgb)}, t)

    def finish(self):
        self._w.finish()
