"""Where a policy's tool goes after a forced miss: `rocoda eval --variant missed_grasp`'s rollouts, traced.

    python scripts/trace_missed_grasp.py CKPT [--rollouts 8] [--seed 1000] [--after 0 10 20 40 60 80]

At each number of control steps after the grasp target slid away, per rollout and as the median over the
rollouts: the tool's height above the target, its distance to the target, to where the target was before
it slid, and (across the table, x-y) to the next subtask's target (on stack_three, the cube to stack on).
A policy that sees the target move heads for it; one that retries where its grasp had been comes back
down at the old place. Prints a table; writes nothing.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the caller chose a backend

import argparse

import numpy as np

from rocoda_torch.eval.evaluate import checkpoint_rollouts
from rocoda_torch.eval.rollout import grasp_target
from rocoda_torch.eval.train import load_checkpoint
from rocoda_torch.sim.tasks import make_task

JUMP = 0.04  # m in one control step: the missed_grasp perturbation moved the target


class Trace:
    def __init__(self, arm: str, target: str, goal: str | None, after: list[int]) -> None:
        self.arm, self.target, self.goal, self.after = arm, target, goal, set(after)
        self.last: dict[int, np.ndarray] = {}
        self.miss: dict[int, tuple[int, np.ndarray]] = {}
        self.rows: dict[int, dict[int, tuple[float, ...]]] = {}

    def __call__(self, rollout: int, t: int, env) -> None:
        scene = env.scene
        p = scene.object_pose_matrix(self.target)[:3, 3].copy()
        before = self.last.get(rollout)
        self.last[rollout] = p
        if rollout not in self.miss:
            if before is not None and np.linalg.norm(p - before) > JUMP:
                self.miss[rollout] = (t, before)
            else:
                return
        start, old = self.miss[rollout]
        k = t - start
        if k not in self.after:
            return
        tool = scene.eef_pose_matrix(self.arm)[:3, 3]
        goal = np.nan
        if self.goal is not None:
            goal = float(np.linalg.norm(tool[:2] - scene.object_pose_matrix(self.goal)[:2, 3]))
        cells = (tool[2] - p[2], np.linalg.norm(tool - p), np.linalg.norm(tool - old), goal)
        self.rows.setdefault(rollout, {})[k] = tuple(100 * float(c) for c in cells)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint")
    parser.add_argument("--rollouts", type=int, default=8)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--after", type=int, nargs="+", default=[0, 10, 20, 40, 60, 80])
    args = parser.parse_args()
    ckpt = load_checkpoint(args.checkpoint)
    task = make_task(ckpt["data"]["task"], **ckpt["data"]["task_config"])
    arm, signal, target = grasp_target(task)
    names = [s.signal for s in task.subtasks]
    following = task.subtasks[names.index(signal) + 1 :]
    goal = next((s.target for s in following if s.target in task.objects and s.target != target), None)
    trace = Trace(arm, target, goal, args.after)
    checkpoint_rollouts(
        args.checkpoint,
        rollouts=args.rollouts,
        seed=args.seed,
        variant="missed_grasp",
        progress=False,
        record_frames=False,
        on_step=trace,
    )
    print(
        f"{args.checkpoint}: {len(trace.miss)} of {args.rollouts} rollouts missed (seed {args.seed}); "
        f"cm: tool height above {target} / to {target} / to where it was / x-y to {goal or '-'}"
    )
    print(
        "steps after " + "".join(f"{'rollout ' + str(i):>26}" for i in sorted(trace.rows)) + f"{'median':>26}"
    )
    for k in sorted(args.after):
        cells = [trace.rows[i].get(k) for i in sorted(trace.rows)]
        present = np.array([c for c in cells if c is not None])
        shown = [" / ".join(f"{v:.1f}" for v in c) if c else "-" for c in cells]
        median = " / ".join(f"{v:.1f}" for v in np.median(present, axis=0)) if len(present) else "-"
        print(f"{k:>11} " + "".join(f"{s:>26}" for s in shown) + f"{median:>26}")


if __name__ == "__main__":
    main()
