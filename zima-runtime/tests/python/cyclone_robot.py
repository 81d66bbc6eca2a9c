#!/usr/bin/env python3
"""A robot on Eclipse Cyclone DDS (the `cyclonedds` Python binding), not on zima's RustDDS.

It speaks ROS 2 on the wire as rmw_cyclonedds does: topics `rt/<name>`, the DDS type names
`<pkg>::msg::dds_::<Type>_` and ROS 2's field layout. It publishes `/joint_states`
(sensor_msgs/JointState), one rgb8 `sensor_msgs/Image` per camera and a `std_msgs/String`
instruction at 50 Hz; it follows every `trajectory_msgs/JointTrajectory` on `/joint_command`
as a position controller (each named joint goes to its first point's position) and records
it. On SIGTERM (or after --seconds) it prints one JSON line: the commands it received with
their receive times.

Usage: cyclone_robot.py --domain D --joints '["j1", ...]' --start '[q, ...]' --cameras N
"""
import argparse
import json
import signal
import sys
import time
from dataclasses import dataclass, field

from cyclonedds.core import Qos, Policy
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time_(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Duration_(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header_(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time_ = field(default_factory=Time_)
    frame_id: str = ""


@dataclass
class String_(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str = ""


@dataclass
class JointState_(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header_ = field(default_factory=Header_)
    name: sequence[str] = field(default_factory=list)
    position: sequence[float64] = field(default_factory=list)
    velocity: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)


@dataclass
class Image_(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header_ = field(default_factory=Header_)
    height: uint32 = 0
    width: uint32 = 0
    encoding: str = ""
    is_bigendian: uint8 = 0
    step: uint32 = 0
    data: sequence[uint8] = field(default_factory=list)


@dataclass
class JointTrajectoryPoint_(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectoryPoint_"):
    positions: sequence[float64] = field(default_factory=list)
    velocities: sequence[float64] = field(default_factory=list)
    accelerations: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)
    time_from_start: Duration_ = field(default_factory=Duration_)


@dataclass
class JointTrajectory_(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectory_"):
    header: Header_ = field(default_factory=Header_)
    joint_names: sequence[str] = field(default_factory=list)
    points: sequence[JointTrajectoryPoint_] = field(default_factory=list)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--domain", type=int, required=True)
    p.add_argument("--joints", required=True, help="JSON list of joint names")
    p.add_argument("--start", required=True, help="JSON list of start positions")
    p.add_argument("--cameras", type=int, default=1)
    p.add_argument("--seconds", type=float, default=60.0)
    a = p.parse_args()
    names = json.loads(a.joints)
    state = [float(v) for v in json.loads(a.start)]
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))

    reliable = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)), Policy.History.KeepLast(5))
    dp = DomainParticipant(a.domain)
    js = DataWriter(dp, Topic(dp, "rt/joint_states", JointState_), qos=reliable)
    imgs = [DataWriter(dp, Topic(dp, f"rt/cam{i}/image_raw", Image_), qos=reliable) for i in range(a.cameras)]
    txt = DataWriter(dp, Topic(dp, "rt/instruction", String_), qos=reliable)
    cmd = DataReader(dp, Topic(dp, "rt/joint_command", JointTrajectory_), qos=reliable)

    received = []
    t0 = time.monotonic()
    k = 0
    while not stop and time.monotonic() - t0 < a.seconds:
        for m in cmd.take(N=64):
            now = time.monotonic() - t0
            point = m.points[0] if m.points else None
            if point is not None:
                for j, v in zip(m.joint_names, point.positions):
                    if j in names:
                        state[names.index(j)] = v
            received.append({"t": now, "names": list(m.joint_names),
                             "positions": list(point.positions) if point else []})
        sec, nsec = divmod(time.time_ns(), 1_000_000_000)
        header = Header_(stamp=Time_(sec=sec, nanosec=nsec), frame_id="base")
        js.write(JointState_(header=header, name=names, position=list(state)))
        for i, w in enumerate(imgs):
            data = [(j * 7 + k + 40 * i) % 256 for j in range(16 * 16 * 3)]
            w.write(Image_(header=header, height=16, width=16, encoding="rgb8", step=48, data=data))
        txt.write(String_(data="reach the red disc"))
        k += 1
        time.sleep(0.02)
    print(json.dumps({"commands": received, "published": k}))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
