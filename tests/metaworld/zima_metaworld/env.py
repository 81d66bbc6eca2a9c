"""Meta-World environments, headless multi-camera rendering and the Sawyer adapter.

The adapter is the Python side of the ``sawyer_metaworld`` embodiment
(``plugins/zima-robot-sawyer``): native state = ``obs[0:4]`` (hand xyz, finger separation with
1 = open), native action = absolute hand target xyz + gripper closing command in ``[0, 1]``.
Meta-World's own action is a delta (``a[0:3]·0.01`` m added to the mocap, ``a[3]`` finger
effort, +1 closes); :func:`target_from_env_action` / :func:`env_action_from_target` convert.
"""

import os
import warnings

# Headless GL before MuJoCo is imported: EGL (Mesa's llvmpipe on a CPU machine), or osmesa.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")

import numpy as np  # noqa: E402

ACTION_SCALE = 0.01  # metres per unit of Meta-World's delta action
CONTROL_DT = 0.0125  # 2.5 ms x frame_skip 5 -> 80 Hz
# Meta-World camera -> zima canvas role (the MCAP topic is /<role>/image_raw/compressed, the
# served key observation/<role>); the same table as plugins/zima-robot-sawyer's CAMERAS.
CAMERAS = [("corner", "exterior_1"), ("corner2", "exterior_2"), ("gripperPOV", "wrist")]
ROLE_TO_CAMERA = {role: cam for cam, role in CAMERAS}


class TaskEnv:
    """One Meta-World environment with its 50 variants (``metaworld.MT1(name, seed)``)."""

    def __init__(self, env_name, benchmark_seed=0):
        import metaworld
        from metaworld.policies import ENV_POLICY_MAP

        self.name = env_name
        self.bench = metaworld.MT1(env_name, seed=benchmark_seed)
        self.env = self.bench.train_classes[env_name]()
        self.expert_cls = ENV_POLICY_MAP[env_name]
        self.max_path_length = self.env.max_path_length
        if abs(self.env.action_scale - ACTION_SCALE) > 1e-12 or abs(self.env.dt - CONTROL_DT) > 1e-9:
            raise RuntimeError(f"{env_name}: action_scale {self.env.action_scale} / dt {self.env.dt} differ from "
                               f"the sawyer_metaworld embodiment's {ACTION_SCALE} / {CONTROL_DT}")
        self._renderer = None
        self.last_goal_distance = None

    def reset(self, variant):
        """Resets to variant ``variant`` (0..49); returns the 39-D observation."""
        tasks = self.bench.train_tasks
        if not 0 <= variant < len(tasks):
            raise SystemExit(f"zima_metaworld: variant {variant} out of range 0..{len(tasks) - 1}")
        self.env.set_task(tasks[variant])
        obs, _ = self.env.reset()
        return obs

    def step(self, env_action):
        """One control step; returns ``(obs, success)``. ``last_goal_distance`` is then the
        environment's ``info["obj_to_target"]`` (metres: the object, or for reach the hand, to
        its goal), or None when the environment does not report it."""
        obs, _reward, _term, _trunc, info = self.env.step(np.asarray(env_action, dtype=np.float64))
        d = info.get("obj_to_target")
        self.last_goal_distance = None if d is None else float(d)
        return obs, bool(info.get("success", 0.0))

    def expert(self):
        """A fresh scripted expert (Meta-World's own policy for this environment)."""
        return self.expert_cls()

    def renderer(self, size):
        if self._renderer is None or self._renderer.size != size:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = FastRenderer(self.env.model, size)
        return self._renderer

    def render(self, size, cameras=None):
        """``{camera: uint8 [size, size, 3]}`` for the given (default: all three) cameras."""
        r = self.renderer(size)
        return {c: r.render(self.env.data, c) for c in (cameras or [c for c, _ in CAMERAS])}

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()


class FastRenderer:
    """Offscreen MuJoCo rendering at a small size, with the costly effects off.

    Meta-World's models ask for 4096² shadow maps and 4× multisampling on a 640×480 offscreen
    buffer: ~0.3 s per frame on llvmpipe whatever the image size. Without shadows, reflections
    and multisampling, and with a buffer of the image's size, a 64×64 frame costs ~25–45 ms
    on this 2-core machine (measured in the README).
    """

    def __init__(self, model, size):
        import mujoco

        self.size = size
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(size, 1)
        model.vis.global_.offheight = max(size, 1)
        try:
            self._r = mujoco.Renderer(model, size, size)
        except Exception as e:  # a missing GL stack is the usual cause
            raise SystemExit(f"zima_metaworld: cannot create a MuJoCo renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {e}\n"
                             "install libegl1 libgl1 libegl-mesa0 libgles2 (EGL) or libosmesa6 and set MUJOCO_GL=osmesa")
        self._flags = [mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION]

    def render(self, data, camera):
        self._r.update_scene(data, camera=camera)
        for f in self._flags:
            self._r.scene.flags[f] = False
        return self._r.render().copy()

    def close(self):
        try:
            self._r.close()
        except Exception:
            pass


def native_state(obs):
    """The ``sawyer_metaworld`` native state: ``obs[0:4]`` (hand xyz, finger separation)."""
    return np.asarray(obs[0:4], dtype=np.float64)


def target_from_env_action(obs, env_action):
    """Meta-World delta action -> native absolute action (target xyz, closing command)."""
    a = np.clip(np.asarray(env_action, dtype=np.float64), -1.0, 1.0)
    return np.concatenate([obs[0:3] + a[0:3] * ACTION_SCALE, [(a[3] + 1.0) / 2.0]])


def env_action_from_target(obs, target):
    """Native absolute action -> Meta-World delta action (clipped to the env's [-1, 1])."""
    t = np.asarray(target, dtype=np.float64)
    delta = (t[0:3] - obs[0:3]) / ACTION_SCALE
    return np.clip(np.concatenate([delta, [2.0 * t[3] - 1.0]]), -1.0, 1.0)


def resize_bilinear(img, h, w):
    """Bilinear resize with zima's ``Canvas::pack`` sampling (pixel centres, edge clamp).

    The server packs the received image the same way again; sending the image already at the
    spec's size makes that a copy, so eval frames equal what training packs from the 64×64
    recordings.
    """
    src_h, src_w = img.shape[0], img.shape[1]
    if (src_h, src_w) == (h, w):
        return img.copy()
    x = img.astype(np.float32) / 255.0
    fy = np.maximum((np.arange(h, dtype=np.float32) + 0.5) * (src_h / h) - 0.5, 0.0)
    fx = np.maximum((np.arange(w, dtype=np.float32) + 0.5) * (src_w / w) - 0.5, 0.0)
    y0 = np.floor(fy).astype(np.int64)
    x0 = np.floor(fx).astype(np.int64)
    ty = (fy - y0)[:, None, None]
    tx = (fx - x0)[None, :, None]
    y1 = np.minimum(y0 + 1, src_h - 1)
    x1 = np.minimum(x0 + 1, src_w - 1)
    y0 = np.minimum(y0, src_h - 1)
    x0 = np.minimum(x0, src_w - 1)
    a = x[y0][:, x0] * (1 - tx) + x[y0][:, x1] * tx
    b = x[y1][:, x0] * (1 - tx) + x[y1][:, x1] * tx
    out = a * (1 - ty) + b * ty
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)
