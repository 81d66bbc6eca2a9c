"""Writes a small LeRobot v3 dataset with the real `lerobot` package, offline.

    python make_lerobot_dataset.py OUT [--vcodec libsvtav1|h264] [--episodes 3] [--frames 24]

An SO-100-shaped recording as LeRobot's `so_follower` writes it: `observation.state` and
`action` named `<motor>.pos` in degrees (the gripper in percent open), two cameras
(`observation.images.front`, `observation.images.wrist`) as MP4 videos, one task per episode.
Each frame shows a coloured square whose position follows the frame, so a reader can check
that it decoded frame `i` of episode `e` and not a neighbour. `OUT/expected.json` holds what
was written — per episode its task, states, actions and the square's corner per frame — and,
per camera and frame, the mean of each 8×8 block of the frame as `lerobot` itself decodes it
(`LeRobotDataset(..., video_backend="pyav")[index]`, RGB 0–255): the reference a reader's
decoded frames are compared with.
"""

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

MOTORS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
H, W = 48, 64
SQUARE = 12
TASKS = ["pick up the red cube", "push the block to the left", "open the gripper"]


def square_corner(episode: int, frame: int) -> tuple[int, int]:
    """Top-left corner (row, col) of the square in frame `frame` of episode `episode`."""
    return (4 + (2 * frame + 5 * episode) % (H - SQUARE - 8), 4 + (3 * frame + 7 * episode) % (W - SQUARE - 8))


def image(episode: int, frame: int, camera: int) -> np.ndarray:
    img = np.full((H, W, 3), 40, dtype=np.uint8)
    r, c = square_corner(episode, frame)
    colour = (230, 30, 30) if camera == 0 else (30, 200, 60)
    img[r : r + SQUARE, c : c + SQUARE] = colour
    return img


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--vcodec", default="libsvtav1")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--fps", type=int, default=30)
    a = p.parse_args()
    out = Path(a.out)
    if out.exists():
        shutil.rmtree(out)
    names = [f"{m}.pos" for m in MOTORS]
    features = {
        "observation.state": {"dtype": "float32", "shape": (len(names),), "names": names},
        "action": {"dtype": "float32", "shape": (len(names),), "names": names},
        "observation.images.front": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create(
        repo_id="zima/so100_fixture",
        fps=a.fps,
        features=features,
        root=out,
        robot_type="so100_follower",
        use_videos=True,
        vcodec=a.vcodec,
    )
    expected = {"fps": a.fps, "vcodec": a.vcodec, "names": names, "episodes": []}
    for e in range(a.episodes):
        task = TASKS[e % len(TASKS)]
        states, actions, corners = [], [], []
        for i in range(a.frames):
            t = i / a.fps
            deg = np.array([20 * np.sin(t + k + e) for k in range(5)], dtype=np.float32)
            state = np.concatenate([deg, np.array([50 + 40 * np.sin(2 * t + e)], dtype=np.float32)])
            action = state + np.float32(1.5)
            ds.add_frame(
                {
                    "observation.state": state,
                    "action": action,
                    "observation.images.front": image(e, i, 0),
                    "observation.images.wrist": image(e, i, 1),
                    "task": task,
                }
            )
            states.append(state.tolist())
            actions.append(action.tolist())
            corners.append(square_corner(e, i))
        ds.save_episode()
        expected["episodes"].append({"task": task, "states": states, "actions": actions, "corners": corners})
    ds.finalize()
    # what lerobot's own loader decodes, frame by frame
    loaded = LeRobotDataset("zima/so100_fixture", root=out, video_backend="pyav")
    for e, ep in enumerate(expected["episodes"]):
        ep["blocks"] = {}
        for key in ("observation.images.front", "observation.images.wrist"):
            frames = []
            for i in range(a.frames):
                x = loaded[e * a.frames + i][key].numpy() * 255.0  # C, H, W
                b = x.reshape(3, H // 8, 8, W // 8, 8).mean(axis=(2, 4))  # C, H/8, W/8
                frames.append([round(float(v), 2) for v in b.transpose(1, 2, 0).reshape(-1)])
            ep["blocks"][key.removeprefix("observation.images.")] = frames
    (out / "expected.json").write_text(json.dumps(expected))
    print(json.dumps({"out": str(out), "episodes": a.episodes, "frames": a.frames, "vcodec": a.vcodec}))


if __name__ == "__main__":
    main()
