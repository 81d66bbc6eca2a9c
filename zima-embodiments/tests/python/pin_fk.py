"""Reference forward kinematics of every URDF in the ``example-robot-data`` package, by Pinocchio.

``python pin_fk.py [--samples N] [--seed S]`` prints one JSON object: the robots folder and, per
URDF file (relative path), either ``pin_error`` (Pinocchio refuses the file) or ``samples``: a
list of ``{"joints": {name: position}, "links": {name: [x, y, z, qx, qy, qz, qw]}}`` with the
pose of every link in the root link's frame. Random positions lie inside each joint's limits
(continuous or unbounded joints in [-pi, pi], prismatic ones without limits in [-1, 1]); mimic
joints follow their targets (``position = multiplier * target + offset``, chains resolved), so
the configuration is one that honours every mimic relation of the file.

Used by ``zima-embodiments/tests/urdf_corpus.rs`` (``ZIMA_PIN_PYTHON`` names a Python with
``pin`` and ``example-robot-data``, as ``.ci/run`` installs).
"""

import json
import math
import os
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin


def robots_dir():
    """The package's robots folder (the cmeel wheel installs it under site-packages)."""
    for entry in sys.path:
        d = os.path.join(entry, "cmeel.prefix", "share", "example-robot-data", "robots")
        if os.path.isdir(d):
            return d
    raise SystemExit("example-robot-data's robots folder is not under any sys.path entry")


def mimics(path):
    """``{joint: (target, multiplier, offset)}`` of the file's ``<mimic>`` tags."""
    out = {}
    for j in ET.parse(path).getroot().findall("joint"):
        m = j.find("mimic")
        if m is not None:
            out[j.get("name")] = (m.get("joint"), float(m.get("multiplier", "1")), float(m.get("offset", "0")))
    return out


def sample(model, rules, rng):
    values = {}
    for jid in range(1, model.njoints):
        j = model.joints[jid]
        name = model.names[jid]
        lo = model.lowerPositionLimit[j.idx_q]
        hi = model.upperPositionLimit[j.idx_q]
        shortname = j.shortname()
        if j.nq == 2:  # continuous: (cos, sin)
            lo, hi = -math.pi, math.pi
        elif not (np.isfinite(lo) and np.isfinite(hi)) or hi - lo > 1e6:
            # JointModelPX/PY/PZ and JointModelPrismaticUnaligned are the prismatic joints
            lo, hi = (-1.0, 1.0) if shortname.startswith("JointModelP") else (-math.pi, math.pi)
        values[name] = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
    # mimic joints follow their targets (targets that are not joints of the model are ignored)
    for _ in range(len(rules) + 1):
        for name, (target, mult, off) in rules.items():
            if name in values and target in values:
                values[name] = mult * values[target] + off
    q = pin.neutral(model)
    for jid in range(1, model.njoints):
        j = model.joints[jid]
        v = values[model.names[jid]]
        if j.nq == 2:
            q[j.idx_q], q[j.idx_q + 1] = math.cos(v), math.sin(v)
        elif j.nq == 1:
            q[j.idx_q] = v
    return values, q


def main():
    args = sys.argv[1:]
    n = int(args[args.index("--samples") + 1]) if "--samples" in args else 3
    seed = int(args[args.index("--seed") + 1]) if "--seed" in args else 0
    rng = np.random.default_rng(seed)
    root = robots_dir()
    files = sorted(
        os.path.relpath(os.path.join(d, f), root)
        for d, _, fs in os.walk(root)
        for f in fs
        if f.endswith(".urdf")
    )
    out = {"robots": root, "pin": pin.__version__, "files": {}}
    for rel in files:
        path = os.path.join(root, rel)
        try:
            model = pin.buildModelFromUrdf(path)
        except Exception as e:  # noqa: BLE001 - any refusal is the reference's answer
            out["files"][rel] = {"pin_error": str(e).splitlines()[0][:200]}
            continue
        data = model.createData()
        rules = mimics(path)
        samples = []
        for _ in range(n):
            values, q = sample(model, rules, rng)
            pin.framesForwardKinematics(model, data, q)
            links = {}
            for fid, f in enumerate(model.frames):
                if f.type == pin.FrameType.BODY:
                    m = data.oMf[fid]
                    quat = pin.Quaternion(m.rotation)
                    links[f.name] = [*map(float, m.translation), float(quat.x), float(quat.y), float(quat.z), float(quat.w)]
            samples.append({"joints": values, "links": links})
        out["files"][rel] = {"samples": samples}
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
