"""The two re-grasping pictures of the docs, on a stack_three expert demo.

- docs/images/missed_grasp.png (docs/policies.md): the demo's own actions replayed with the missed_grasp
  perturbation: the step the gripper first closes near the green cube, the step after the cube has slid
  away, and the fingers shut on air a few steps later, beside the same step of the unperturbed replay.
- docs/images/causal_gripper_range.png (docs/causal.md): a CausalResample counterfactual with
  `gripper_openings="range"`: the source's approach, the same state with the drawn opening (the grip
  closed while approaching), and the difference, from the wrist camera.
"""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import numpy as np
from PIL import Image

from rocoda_torch.eval.perturb import MissedGrasp
from rocoda_torch.eval.rollout import grasp_target
from rocoda_torch.pictures import label, widest_finger_change
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.transforms import CausalResample

ROOT = Path(__file__).resolve().parent.parent
IMAGES = ROOT / "docs" / "images"
SIZE = 168
AFTER = 12  # steps after the slide at which the fingers are shown shut


def _save(grid: np.ndarray, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.partial.png")
    Image.fromarray(grid).save(tmp)
    os.replace(tmp, path)
    print(f"wrote {path}")


def _replay(demo, perturb: bool):
    """Frames (agentview) at every step of the demo's actions replayed, and the step of the slide."""
    env = TaskEnv(make_task("stack_three"))
    arm, signal, target = grasp_target(env.task)
    env.start_episode(np.asarray(demo.states[0]))
    miss = MissedGrasp(env, arm, target, np.random.default_rng(0)) if perturb else None
    frames, slid, grasped = [], None, False
    for t, action in enumerate(np.asarray(demo.actions)):
        if miss is not None and not miss.moved:
            miss.before_step(float(action[6]), grasped)
            if miss.moved:
                slid = t
                frames.append(env.render("agentview", SIZE, SIZE))  # just after the slide
        env.step(action)
        grasped = grasped or env.signals()[signal]
        frames.append(env.render("agentview", SIZE, SIZE))
        if slid is not None and t > slid + AFTER:
            break
    return frames, slid


def missed_grasp(demo) -> None:
    perturbed, slid = _replay(demo, perturb=True)
    plain, _ = _replay(demo, perturb=False)
    tiles = [
        label(perturbed[slid - 1], f"step {slid}: closing near the cube"),
        label(perturbed[slid], "the cube slides 8 cm"),
        label(perturbed[slid + AFTER], f"step {slid + AFTER}: shut on air"),
        label(plain[slid + AFTER - 1], f"step {slid + AFTER}, unperturbed"),
    ]
    _save(np.concatenate(tiles, axis=1), IMAGES / "missed_grasp.png")


def gripper_range(demos) -> None:
    transform = CausalResample(num_per_episode=1, gripper_openings="range")
    out, _ = transform.generate(demos, seed=0)
    env = transform.bound.env
    fingers = 1 + env.controllers["robot0"].finger_qpos_idx
    best = widest_finger_change(out, demos, fingers)
    _, cf, t = best
    src = np.asarray(demos[cf.provenance.source_demo].states)
    opening = lambda s: 1000 * float(np.abs(s[fingers]).sum())
    only_fingers = src[t].copy()  # the drawn opening alone (the counterfactual's cubes moved too)
    only_fingers[fingers] = cf.states[t, fingers]
    tiles = []
    for cam in ("robot0_eye_in_hand",):  # the front camera sees the arm too small to tell
        env.set_render_state(src[t])
        a = env.scene.render(cam, SIZE, SIZE)
        env.set_render_state(only_fingers)
        b = env.scene.render(cam, SIZE, SIZE)
        d = np.clip(np.abs(a.astype(int) - b.astype(int)).sum(axis=-1) * 3, 0, 255).astype(np.uint8)
        tiles += [
            label(a, f"source, fingers {opening(src[t]):.0f} mm"),
            label(b, f"drawn opening, {opening(cf.states[t]):.0f} mm"),
            label(np.repeat(d[..., None], 3, axis=-1), f"{cam}: difference x3"),
        ]
    _save(np.concatenate(tiles, axis=1), IMAGES / "causal_gripper_range.png")


def main() -> None:
    demos, _ = collect_expert_demos("stack_three", 4, seed=0, cameras=())
    missed_grasp(demos[0])
    gripper_range(demos)


if __name__ == "__main__":
    main()
