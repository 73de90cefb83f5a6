"""Where a policy's gripper closes on the object of its task's first grasp, beside where the demos it was
trained on close: the measurement behind "the grasp rate does not rise with the demos", which the
subtask rates cannot explain.

    python benchmarks/grasp_error.py CKPT [CKPT ...] [--rollouts 20] [--seed 1000] [--demos 200]
        [--page grasp_error] [--execution HOW ...]

Each checkpoint (e.g. a `paper_tables.py` run's last `checkpoints/step_*.pt`) is rolled out as `rocoda eval`
does, on the same initial scenes for the same `--seed` (`paper_tables.py` evaluates training seed S with
seed 1000 + S, so its first rollouts are these). The grasp is the task's first subtask with a signal and a
target object (coffee: the pod; stack_three: the first cube). At the first control step whose gripper
command closes (the command > 0), the script reads the object's centre in the gripper's frame:

- along: along the fingers' closing axis (what the open fingers' span forgives);
- across: the other horizontal axis of the hand (what the finger pads' width forgives);
- height: the grip point above the object's centre, in the world's z;
- pushed: how far the object has moved on the table since the episode began (the approach shoved it);
- follows: the slope of the grip point's world x (and y) at the first close on the object's starting x
  (y) over the rollouts: 1 when the gripper goes wherever the object is, 0 when it closes at one place;

and whether that first close ends in the grasp signal before the gripper reopens, and whether the rollout
ever grasps. The same is read from the checkpoint's own training data (rebuilt from its config: the cache
serves it), in the first `--demos` episodes, from the recorded state after each one's first closing action,
so the rollouts' errors stand next to the spread the policy was shown. With `--execution` (repeatable),
each checkpoint is rolled out under each way of executing its chunks, on the same scenes, one row each
(named `[how]` where it is not ACT's ensembling); its demos are read once. The table goes to
docs/benchmarks/PAGE.md and the picture to docs/images/PAGE.png; nothing in the run folders is written.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the caller chose a backend

import argparse
import math
from dataclasses import asdict, dataclass

import numpy as np
from _plot import scatter_panels
from _report import report, table
from _runs import (
    EXECUTION_HELP,
    EXECUTION_NOTE,
    checkpoint_arguments,
    gripper_column,
    median,
    parse_execution,
    per_checkpoint,
    run_label,
    shown,
    slope,
    training_episodes,
)

from rocoda_torch.eval.evaluate import checkpoint_rollouts
from rocoda_torch.eval.rollout import grasp_target
from rocoda_torch.eval.train import load_checkpoint
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.sim.tasks.coffee import POD_RADIUS


@dataclass
class Close:
    """The object at a gripper's first close, in the gripper's frame (m), and what came of it."""

    along: float
    across: float
    height: float
    pushed: float
    step: int
    grip_xy: tuple[float, float]  # the grip point on the table's plane (world frame)
    start_xy: tuple[float, float]  # the object's position when the episode began
    grasped: bool = False  # the grasp signal came on before the gripper reopened


def close_at(env, arm: str, obj: str, start_xy: np.ndarray, step: int) -> Close:
    scene = env.scene
    T = scene.eef_pose_matrix(arm)
    p = scene.object_pose_matrix(obj)[:3, 3]
    local = T[:3, :3].T @ (p - T[:3, 3])  # grip frame: y the closing axis, z the approach
    return Close(
        along=float(local[1]),
        across=float(local[0]),
        height=float(T[2, 3] - p[2]),
        pushed=float(np.linalg.norm(p[:2] - start_xy)),
        step=step,
        grip_xy=(float(T[0, 3]), float(T[1, 3])),
        start_xy=(float(start_xy[0]), float(start_xy[1])),
    )


@dataclass
class RolloutWatch:
    """One rollout: its first close, and whether it ever grasped."""

    first: Close | None = None
    closed: bool = False  # the gripper is commanded closed now
    settled: bool = False  # the first close period is over
    ever: bool = False
    start_xy: np.ndarray | None = None


class GraspWatch:
    def __init__(self, arm: str, signal: str, obj: str) -> None:
        self.arm, self.signal, self.obj = arm, signal, obj
        self.rollouts: dict[int, RolloutWatch] = {}

    def __call__(self, rollout: int, t: int, env) -> None:
        w = self.rollouts.setdefault(rollout, RolloutWatch())
        if w.start_xy is None:
            # after the first action: the object has not been reached in one control step
            w.start_xy = env.scene.object_pose_matrix(self.obj)[:2, 3].copy()
        closing = env.controllers[self.arm].gripper_goal > 0
        on = bool(env.signals().get(self.signal, False))
        w.ever |= on
        if closing and w.first is None:
            w.first = close_at(env, self.arm, self.obj, w.start_xy, t)
        if w.first is not None and not w.settled:
            w.first.grasped |= on
            w.settled = w.closed and not closing  # reopened: the first close is over
        w.closed = closing


def demo_closes(ckpt: dict, count: int) -> list[Close]:
    """The first close of each of the first `count` training episodes of the checkpoint's data."""
    env, episodes = training_episodes(ckpt, count)
    arm, _, obj = grasp_target(env.task)
    col = gripper_column(env, arm)
    closes = []
    for e in episodes:
        shut = np.flatnonzero(e.actions[:, col] > 0)
        if not len(shut) or shut[0] + 1 >= len(e):
            continue
        t = int(shut[0])
        env.set_state(e.states[0])
        start_xy = env.scene.object_pose_matrix(obj)[:2, 3].copy()
        env.set_state(e.states[t + 1])  # after the first closing action, as the rollouts are read
        closes.append(close_at(env, arm, obj, start_xy, t))
    env.scene.close()
    return closes


def watch_checkpoint(path: str, rollouts: int, seed: int, demos: int, execution: str = "ensemble") -> dict:
    """Plain values (a worker process hands them back): the rollouts' and the demos' closes, the actions
    executed as `execution` (an --execution value) says."""
    ckpt = load_checkpoint(path)
    task = make_task(ckpt["data"]["task"], **ckpt["data"]["task_config"])
    arm, signal, obj = grasp_target(task)
    watch = GraspWatch(arm, signal, obj)
    _, outcome = checkpoint_rollouts(
        path,
        rollouts=rollouts,
        seed=seed,
        progress=False,
        record_frames=False,
        on_step=watch,
        **parse_execution(execution),
    )
    n = len(outcome.success)
    ws = [watch.rollouts.get(i, RolloutWatch()) for i in range(n)]
    return {
        "task": task.name,
        "object": obj,
        "rollouts": [asdict(w.first) if w.first else None for w in ws],
        "ever": [w.ever for w in ws],
        "demos": [asdict(c) for c in demo_closes(ckpt, demos)] if demos else [],
    }


def spread(values: list[float]) -> str:
    """Median and the 10-90 % range, in mm."""
    if not values:
        return "-"
    lo, mid, hi = np.percentile(np.asarray(values) * 1000, [10, 50, 90])
    return f"{mid:+.0f} ({lo:+.0f} .. {hi:+.0f})"


def follows(closes: list[Close], axis: int) -> str:
    """The slope of where the gripper closes on where the object started, along one world axis: 1 when the
    gripper goes wherever the object is, 0 when it closes at one place whatever the scene."""
    return slope([c.start_xy[axis] for c in closes], [c.grip_xy[axis] for c in closes])


def row(name: str, closes: list[Close], n: int, ever: int | None) -> list[str]:
    """`ever` None: a row of recorded demos, where nothing is stepped, so no grasp is judged."""
    col = lambda k: [getattr(c, k) for c in closes]
    return [
        name,
        f"{len(closes)} / {n}",
        "-" if ever is None else f"{sum(c.grasped for c in closes)}",
        "-" if ever is None else f"{ever}",
        spread(col("along")),
        spread(col("across")),
        spread(col("height")),
        median(col("pushed"), 1000),
        median(col("step"), 1),
        follows(closes, 0),
        follows(closes, 1),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoints", nargs="+", help="checkpoints of policies for one task")
    checkpoint_arguments(parser)
    parser.add_argument("--demos", type=int, default=200, help="training episodes read per checkpoint")
    parser.add_argument(
        "--quick", action="store_true", help="3 rollouts and 10 demos a checkpoint (no picture)"
    )
    parser.add_argument(
        "--page",
        default="grasp_error",
        help="the report's name: docs/benchmarks/PAGE.md and docs/images/PAGE.png (so that one set of "
        "checkpoints does not replace another's)",
    )
    parser.add_argument("--execution", action="append", metavar="HOW", help=EXECUTION_HELP)
    args = parser.parse_args()
    executions = args.execution or ["ensemble"]
    for how in executions:
        parse_execution(how)  # a bad value ends the run before any rollout
    rollouts, demos = (3, 10) if args.quick else (args.rollouts, args.demos)
    # One row a (checkpoint, execution); a checkpoint's demos are read with its first execution only.
    runs = [(path, how) for path in args.checkpoints for how in executions]
    labels = [run_label(path) + ("" if how == "ensemble" else f" [{how}]") for path, how in runs]
    jobs = [(path, rollouts, args.seed, demos if how == executions[0] else 0, how) for path, how in runs]
    watched = per_checkpoint(watch_checkpoint, jobs, args.workers)
    first = {path: w for (path, how), w in zip(runs, watched, strict=True) if how == executions[0]}
    for (path, _), w in zip(runs, watched, strict=True):
        w["demos"] = first[path]["demos"]
    rows, results = [], {}
    for (_, how), name, w in zip(runs, labels, watched, strict=True):
        firsts = [Close(**c) for c in w["rollouts"] if c is not None]
        if how == executions[0]:
            shown_demos = [Close(**c) for c in w["demos"]]
            rows.append(row(f"{name.split(' [')[0]}: training demos", shown_demos, len(shown_demos), None))
        rows.append(row(f"{name}: rollouts", firsts, len(w["rollouts"]), sum(w["ever"])))
        tag = name.partition(" [")[2].rstrip("]").replace(":", "")
        key = name.split("-")[0].replace("/", "_") + (f"_{tag}" if tag else "")  # <row>_seed<S>[_<how>]
        n = len(w["rollouts"])
        results[f"first_close_grasp_rate_{key}"] = sum(c.grasped for c in firsts) / n if n else math.nan
    task = watched[0]["task"] if watched else "-"
    obj = watched[0]["object"] if watched else "-"
    header = [
        "run",
        "closed",
        "first close grasped",
        "ever grasped",
        "along the closing axis, mm: median (10-90 %)",
        "across it, mm",
        "grip point above the centre, mm",
        "median pushed, mm",
        "median step",
        "follows the object in x",
        "in y",
    ]
    body = (
        f"Task `{task}`, object `{obj}`. {rollouts} rollouts a checkpoint, seed {args.seed}; the first "
        f"{demos} training episodes of each checkpoint's data beside its rollouts. Offsets are the object's "
        "centre in the gripper's frame at the first closing step. The demo rows read recorded "
        'states (nothing is stepped, so no grasp is judged there; every kept demo succeeded). "Follows '
        "the object\": the slope of the grip point's world x (y) at the first close on the object's x (y) "
        "when the episode began (1: the gripper goes where the object is; 0: it closes at one place "
        "whatever the scene). The checkpoints "
        f"(with `--rollouts {rollouts} --seed {args.seed} --demos {demos}"
        + "".join(f" --execution {how}" for how in executions if args.execution)
        + "`):\n\n"
        + "".join(f"- `{shown(p)}`\n" for p in args.checkpoints)
        + ("" if executions == ["ensemble"] else EXECUTION_NOTE)
        + "\n"
        + table(header, rows)
    )
    if not args.quick:  # a quick run must not replace the picture the docs show
        ring = POD_RADIUS if task == "coffee" else None
        panels = []
        for name, w in zip(labels, watched, strict=True):
            demo_points = [(c["across"] * 1000, c["along"] * 1000, None) for c in w["demos"]]
            rollout_points = [
                (c["across"] * 1000, c["along"] * 1000, 2 if c["grasped"] else 3)
                for c in w["rollouts"]
                if c is not None
            ]
            run, _, how = name.partition(" [")
            panels.append((run.split("-")[0] + (f" [{how}" if how else ""), demo_points + rollout_points))
        scatter_panels(
            args.page,
            f"{task}: the {obj}'s centre in the gripper's frame at the first close",
            panels,
            span=60,
            axes=("across the closing axis (mm)", "along it (mm)"),
            note="grey: training demos; green: rollouts whose first close grasped; red: the others"
            + ("; circle: the pod's radius" if ring else ""),
            ring=ring * 1000 if ring else None,
        )
    report(
        "grasp_error",
        "Where the gripper first closes on the object it should grasp",
        body,
        results,
        args.quick,
        page=args.page,
    )


if __name__ == "__main__":
    main()
