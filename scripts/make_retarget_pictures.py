"""Pictures for docs/retarget.md: a source demo and several SE3Retarget demos of each task, each shown at
its first frame with its end-effector path drawn over the agentview image. Writes
docs/images/retarget_<task>.png."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import math
from pathlib import Path

import mujoco
import numpy as np
from PIL import Image, ImageDraw

from rocoda_torch.pictures import label
from rocoda_torch.sim.boundary import make_env
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.transforms.se3_retarget import SE3Retarget

OUT = Path(__file__).resolve().parent.parent / "docs" / "images"
COLOURS = [(255, 60, 60), (60, 200, 255)]  # per arm


def project(env: TaskEnv, camera: str, points: np.ndarray, size: int) -> np.ndarray:
    """Pixel coordinates of world points in a named camera (MuJoCo cameras look along their -z)."""
    m, d = env.model, env.scene.data
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    pos, R = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
    local = (points - pos) @ R
    f = (size / 2) / math.tan(math.radians(m.cam_fovy[cam]) / 2)
    u = f * local[:, 0] / -local[:, 2] + size / 2
    v = -f * local[:, 1] / -local[:, 2] + size / 2
    return np.stack((u, v), axis=1)


def tile(env: TaskEnv, episode, camera: str, size: int, text: str) -> np.ndarray:
    env.set_state(episode.states[0])
    img = Image.fromarray(env.render(camera, size, size))
    draw = ImageDraw.Draw(img)
    eef = episode.datagen.eef_pose
    eef = eef[:, None] if eef.ndim == 3 else eef
    for arm in range(eef.shape[1]):
        px = project(env, camera, eef[:, arm, :3, 3], size)
        draw.line([tuple(p) for p in px], fill=COLOURS[arm % 2], width=2)
    return label(np.asarray(img), text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=240)
    parser.add_argument("--count", type=int, default=4)
    parser.add_argument("--tasks", default="stack_three,pick_place,coffee,three_piece_assembly,transport")
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for task in args.tasks.split(","):
        demos, _ = collect_expert_demos(task, 10, seed=0, cameras=())
        generated, _ = SE3Retarget(args.count).generate(demos, seed=0)
        env = make_env(demos)
        tiles = [tile(env, demos[0], "agentview", args.size, "source demo_0")]
        for ep in generated:
            src = ep.provenance.params["segments"][0]["source"]
            tiles.append(tile(env, ep, "agentview", args.size, f"retargeted from {src}"))
        path = OUT / f"retarget_{task}.png"
        Image.fromarray(np.concatenate(tiles, axis=1)).save(path)
        print(path)


if __name__ == "__main__":
    main()
