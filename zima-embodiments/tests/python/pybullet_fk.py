"""Reference forward kinematics of one URDF by pybullet, in the format of `tests/fixtures/*/fk_reference.json`.

    python pybullet_fk.py ROBOT.urdf OUT.json [--samples 32] [--seed 0]

The base is fixed at the origin; sample 0 sets every movable joint to 0, the others draw each
joint uniformly inside its limits (continuous joints in [-pi, pi]). Mimic joints are not
enforced: every movable joint is set on its own. `link_poses` holds the world pose of every
link frame (`getLinkState(..., computeForwardKinematics=True)`: positions, quaternions x y z w).
pybullet reads a copy without `<visual>` and `<collision>` elements (kinematics only: it refuses some mesh formats,
such as `.glb`, that they name), written beside the file.
"""

import json
import math
import os
import random
import re
import sys

import pybullet as p


def main() -> None:
    args = sys.argv[1:]
    urdf, out = args[0], args[1]
    n = int(args[args.index("--samples") + 1]) if "--samples" in args else 32
    rng = random.Random(int(args[args.index("--seed") + 1]) if "--seed" in args else 0)
    text = open(urdf).read()
    stripped = os.path.join(os.path.dirname(os.path.abspath(urdf)), ".kinematics_only.urdf")
    with open(stripped, "w") as f:
        f.write(re.sub(r"<(visual|collision)\b.*?</\1>", "", text, flags=re.S))
    p.connect(p.DIRECT)
    try:
        body = p.loadURDF(stripped, useFixedBase=True)
    finally:
        os.remove(stripped)
    base = p.getBodyInfo(body)[0].decode()
    joints = []
    for i in range(p.getNumJoints(body)):
        info = p.getJointInfo(body, i)
        kind = {p.JOINT_REVOLUTE: "revolute", p.JOINT_PRISMATIC: "prismatic"}.get(info[2])
        if kind is not None:
            lo, hi = info[8], info[9]
            if hi < lo:
                lo, hi = -math.pi, math.pi
            joints.append({"index": i, "name": info[1].decode(), "type": kind, "lower": lo, "upper": hi})
    samples = []
    for s in range(n):
        positions = {}
        for j in joints:
            v = 0.0 if s == 0 else rng.uniform(j["lower"], j["upper"])
            p.resetJointState(body, j["index"], v)
            positions[j["name"]] = v
        poses = {}
        for i in range(p.getNumJoints(body)):
            st = p.getLinkState(body, i, computeForwardKinematics=True)
            name = p.getJointInfo(body, i)[12].decode()
            poses[name] = {"position": list(st[4]), "quaternion_xyzw": list(st[5])}
        samples.append({"joint_positions": positions, "link_poses": poses})
    ref = {
        "generator": f"pybullet {p.getAPIVersion()}, getLinkState(..., computeForwardKinematics=True) world link frames",
        "base_link": base,
        "base_pose": "identity",
        "note": "mimic joints are NOT enforced: every movable joint is set independently to the listed value",
        "movable_joints": [{k: j[k] for k in ("name", "type", "lower", "upper")} for j in joints],
        "samples": samples,
    }
    with open(out, "w") as f:
        json.dump(ref, f)


if __name__ == "__main__":
    main()
