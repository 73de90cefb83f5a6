"""The gripper-factorisation picture of docs/causal.md: on the robosuite-recorded Panda file, the step where
a counterfactual's finger opening differs most from its source's (taken from a donor while the gripper
touches nothing), seen by the wrist camera and the side camera: the source's state, the same state with the
counterfactual's finger opening, and the difference.
Writes docs/images/causal_gripper.png."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import numpy as np
from PIL import Image

from rocoda_torch.io import read_robomimic
from rocoda_torch.pictures import label, widest_finger_change
from rocoda_torch.transforms import CausalResample

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "images" / "causal_gripper.png"
SIZE = 168


def main() -> None:
    episodes = read_robomimic(ROOT / "tests" / "fixtures" / "robosuite" / "stack_panda.hdf5")
    transform = CausalResample(num_per_episode=2)
    out, _ = transform.generate(episodes, seed=0)
    env = transform.bound.env
    fingers = 1 + env.controllers["robot0"].finger_qpos_idx
    best = widest_finger_change(out, episodes, fingers)
    gap, cf, t = best
    src = np.asarray(episodes[cf.provenance.source_demo].states)
    tiles = []
    # The counterfactual's finger opening alone, on the source's state (its objects moved too).
    only_fingers = src[t].copy()
    only_fingers[fingers] = cf.states[t, fingers]
    for cam in ("robot0_eye_in_hand", "sideview"):
        env.set_render_state(src[t])
        a = env.scene.render(cam, SIZE, SIZE)
        env.set_render_state(only_fingers)
        b = env.scene.render(cam, SIZE, SIZE)
        d = np.clip(np.abs(a.astype(int) - b.astype(int)).sum(axis=-1) * 3, 0, 255).astype(np.uint8)
        opening = lambda s: 1000 * float(np.abs(s[fingers]).sum())
        tiles += [
            label(a, f"source, fingers {opening(src[t]):.1f} mm"),
            label(b, f"donor's opening, {opening(cf.states[t]):.1f} mm"),
            label(np.repeat(d[..., None], 3, axis=-1), f"{cam}: difference x3"),
        ]
    grid = np.concatenate([np.concatenate(tiles[:3], axis=1), np.concatenate(tiles[3:], axis=1)], axis=0)
    tmp = OUT.with_name(f".{OUT.name}.partial.png")
    Image.fromarray(grid).save(tmp)
    os.replace(tmp, OUT)
    print(f"wrote {OUT} (step {t} of {cf.name}, finger opening differs by {1000 * gap:.1f} mm)")


if __name__ == "__main__":
    main()
