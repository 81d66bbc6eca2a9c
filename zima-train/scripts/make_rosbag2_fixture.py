#!/usr/bin/env python3
"""Writes the rosbag2 fixtures of zima-train/tests/mcap_ros2.rs with the Python `rosbags` writer.

- `ros2_bag/`: a rosbag2 folder (`metadata.yaml` + `ros2_bag.mcap`, MCAP storage, ROS 2
  Humble types), a teleoperation recording as a robot logs it: no action topic, no `/episode`
  markers (the file is one episode):
  - `/joint_states` (sensor_msgs/msg/JointState) at 10 Hz, k = 0..19, t = T0 + k * 100 ms:
    names j1..j3, position[j] = 0.01 k + 0.1 j, velocity[j] = 0.0
  - `/front/image_raw` (sensor_msgs/msg/Image rgb8 16x16) at 5 Hz, f = 0..9,
    t = T0 + f * 200 ms: pixel (x, y) = ((16 x + f) % 256, (16 y) % 256, (x + y + 10 f) % 256)
  - `/instruction` (std_msgs/msg/String): "wipe the table" at T0
- `ros2_bag_sqlite3/`: the same `/instruction` message in the SQLite storage, which zima
  refuses by name.

The Rust test checks every value above exactly, so change both together.
Usage: python make_rosbag2_fixture.py [OUT_DIR]   (needs `pip install rosbags`)
"""
import shutil
import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

T0 = 1_700_000_000 * 1_000_000_000
MS = 1_000_000
W = H = 16

ts = get_typestore(Stores.ROS2_HUMBLE)
Time = ts.types["builtin_interfaces/msg/Time"]
Header = ts.types["std_msgs/msg/Header"]
JointState = ts.types["sensor_msgs/msg/JointState"]
Image = ts.types["sensor_msgs/msg/Image"]
String = ts.types["std_msgs/msg/String"]


def header(t):
    return Header(stamp=Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000), frame_id="base")


def write_teleop(path):
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        js = w.add_connection("/joint_states", JointState.__msgtype__, typestore=ts)
        img = w.add_connection("/front/image_raw", Image.__msgtype__, typestore=ts)
        ins = w.add_connection("/instruction", String.__msgtype__, typestore=ts)
        w.write(ins, T0, ts.serialize_cdr(String(data="wipe the table"), String.__msgtype__))
        for k in range(20):
            t = T0 + k * 100 * MS
            if k % 2 == 0:
                f = k // 2
                px = np.zeros((H, W, 3), dtype=np.uint8)
                for y in range(H):
                    for x in range(W):
                        px[y, x] = ((16 * x + f) % 256, (16 * y) % 256, (x + y + 10 * f) % 256)
                msg = Image(header=header(t), height=H, width=W, encoding="rgb8", is_bigendian=0, step=3 * W,
                            data=px.reshape(-1))
                w.write(img, t, ts.serialize_cdr(msg, Image.__msgtype__))
            msg = JointState(header=header(t), name=["j1", "j2", "j3"],
                             position=np.array([0.01 * k + 0.1 * j for j in range(3)], dtype=np.float64),
                             velocity=np.zeros(3, dtype=np.float64), effort=np.zeros(0, dtype=np.float64))
            w.write(js, t, ts.serialize_cdr(msg, JointState.__msgtype__))


def write_sqlite(path):
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        ins = w.add_connection("/instruction", String.__msgtype__, typestore=ts)
        w.write(ins, T0, ts.serialize_cdr(String(data="wipe the table"), String.__msgtype__))


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent.parent / "tests" / "fixtures")
    for name, write in (("ros2_bag", write_teleop), ("ros2_bag_sqlite3", write_sqlite)):
        shutil.rmtree(out / name, ignore_errors=True)
        write(out / name)
        print("wrote", out / name, sorted(p.name for p in (out / name).iterdir()))


if __name__ == "__main__":
    main()
