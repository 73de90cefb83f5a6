"""The picture of docs/external.md: for each robosuite-recorded fixture (Panda, UR5e), a frame robosuite
recorded, our re-render of the same state, a counterfactual of it (CausalResample) and a frame of a
retargeted demo (SE3Retarget) in a new scene, each from both cameras. Writes docs/images/external.png."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import numpy as np
from PIL import Image

from rocoda_torch.io import read_robomimic
from rocoda_torch.pictures import label
from rocoda_torch.transforms import CausalResample, SE3Retarget

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures" / "robosuite"
OUT = ROOT / "docs" / "images" / "external.png"
CAMERAS = ("agentview", "robot0_eye_in_hand")
SCALE = 2  # 84-pixel frames shown twice their size


def tile(img: np.ndarray, text: str) -> np.ndarray:
    big = np.asarray(Image.fromarray(img).resize((img.shape[1] * SCALE, img.shape[0] * SCALE), Image.NEAREST))
    return label(big, text)


def row(robot: str) -> np.ndarray:
    episodes = read_robomimic(FIXTURES / f"stack_{robot}.hdf5")
    transform = CausalResample(num_per_episode=4)
    cfs, _ = transform.generate(episodes)
    env = transform.bound.env
    # The first counterfactual that moved cubeB in the approach phase, and a frame in that phase.
    cf = next(e for e in cfs if any(a["start"] == 0 for a in e.provenance.params["assignments"]))
    source = episodes[cf.provenance.source_demo]
    t = next(a["end"] for a in cf.provenance.params["assignments"] if a["start"] == 0) // 2
    generated, _ = SE3Retarget(1, max_attempts=10).generate(episodes)
    new = generated[0]
    grasp = int(np.argmax(new.datagen.subtask_term_signals["grasp"] > 0))
    tiles = []
    for cam in CAMERAS:
        recorded = np.asarray(source.obs[f"{cam}_image"][t])[::-1]  # robosuite's frames are upside down
        env.set_render_state(np.asarray(source.states)[t])
        rerender = env.scene.render(cam, 84, 84)
        env.set_render_state(cf.states[t])
        counterfactual = env.scene.render(cam, 84, 84)
        env.set_render_state(np.asarray(new.states)[max(grasp - 8, 0)])
        retargeted = env.scene.render(cam, 84, 84)
        diff = np.abs(rerender.astype(float) - recorded).mean()
        tiles += [
            tile(recorded, f"{robot}: robosuite's frame"),
            tile(rerender, f"re-render ({diff:.2f})"),
            tile(counterfactual, "counterfactual"),
            tile(retargeted, "SE3 retargeted"),
        ]
    return np.concatenate(tiles, axis=1)


def main() -> None:
    grid = np.concatenate([row("panda"), row("ur5e")], axis=0)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp = OUT.with_name(f".{OUT.name}.partial.png")
    Image.fromarray(grid).save(tmp)
    os.replace(tmp, OUT)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
