"""Pictures for docs/causal.md: per task, one source frame and several validated counterfactuals of it
(CausalResample in online mode, different item indices). Writes docs/images/causal_<task>.png."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from rocoda_torch.pictures import label
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample

OUT = Path(__file__).resolve().parent.parent / "docs" / "images"
# (task, task config, phase per arm to show, camera, crop as fractions x0 y0 x1 y1 of a larger render)
SHOTS = [
    ("stack_three", {}, (0,), "agentview", None),
    ("stack_three", {}, (2,), "agentview", None),
    ("pick_place", {"num_distractors": 5}, (0,), "agentview", None),
    ("transport_handover", {}, (1, 2), "agentview", None),
    ("transport_handover", {}, (1, 2), "agentview", (0.5, 0.45, 0.8, 0.75)),  # zoom on the cube in bin_front
]


def render(env, camera: str, size: int, crop) -> np.ndarray:
    if crop is None:
        return env.render(camera, size, size)
    x0, y0, x1, _ = crop  # square tiles: the crop height follows from its width
    big = round(size / (x1 - x0))
    img = env.render(camera, big, big)
    top, left = round(y0 * big), round(x0 * big)
    return np.ascontiguousarray(img[top : top + size, left : left + size])


def row(task: str, config: dict, phases, camera: str, crop, size: int, count: int) -> np.ndarray:
    demos, _ = collect_expert_demos(task, 8, seed=0, cameras=(), task_config=config)
    cr = CausalResample(mode="online").prepare(demos)
    source = demos[0]
    labels = cr.phase_table.labels(source.name)
    frames = np.flatnonzero(np.all(labels == np.array(phases), axis=1))
    t = int(frames[len(frames) // 2])
    env = cr.bound.env
    env.set_state(source.states[t])
    tiles = [label(render(env, camera, size, crop), f"{task} source t={t}")]
    for i in range(count):
        state = cr.sample(source.name, [t], seed=0, epoch=0, index=i)[0]
        env.set_state(state)
        tiles.append(label(render(env, camera, size, crop), f"counterfactual {i + 1}"))
    return np.concatenate(tiles, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=200)
    parser.add_argument("--count", type=int, default=4)
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    by_task: dict[str, list[np.ndarray]] = {}
    for task, config, phases, camera, crop in SHOTS:
        by_task.setdefault(task, []).append(row(task, config, phases, camera, crop, args.size, args.count))
    for task, rows in by_task.items():
        path = OUT / f"causal_{task}.png"
        Image.fromarray(np.concatenate(rows, axis=0)).save(path)
        print(path)


if __name__ == "__main__":
    main()
