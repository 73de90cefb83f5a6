"""Shared by the benchmark scripts that read `paper_tables.py` run folders: names and paths for reports."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def run_label(checkpoint: str) -> str:
    """`<row>/seed<S>-<digest>`: the run folder a checkpoint (`<run>/checkpoints/step_*.pt`) is in."""
    run = Path(checkpoint).resolve().parent.parent
    return f"{run.parent.name}/{run.name}"


def shown(path: str) -> str:
    """`path` with the home folder as `~`, so that a report names no user."""
    home = str(Path.home())
    full = str(Path(path).resolve())
    return "~" + full[len(home) :] if full.startswith(home + os.sep) else full


def median(values: list[float], scale: float, digits: int = 1) -> str:
    """The median of `values` times `scale`, as text; '-' for none."""
    return f"{np.median(values) * scale:.{digits}f}" if values else "-"


def slope(x: list[float], y: list[float]) -> str:
    """The least-squares slope of y on x, as a table cell ("-" under three points or with x constant): 1
    when y goes wherever x is, 0 when y stays at one place whatever x."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(x) < 3 or x.std() == 0:
        return "-"
    return f"{np.polyfit(x, y, 1)[0]:.2f}"


def checkpoint_arguments(parser) -> None:
    """The options of a script that rolls out checkpoints: --rollouts, --seed, --workers."""
    parser.add_argument("--rollouts", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument(
        "--workers", type=int, default=1, help="checkpoints rolled out at once, one a process"
    )


EXECUTION_HELP = (
    "how the policy's actions are executed; repeat to roll out each checkpoint under several: 'ensemble' "
    "(ACT's temporal ensembling, k = 0.01: the default), 'ensemble:K' (weights exp(-K i), i = 0 for the "
    "oldest prediction), 'every:N' (a chunk executed open loop, a new one every N steps), 'chunk' (a new "
    "chunk when the last has run out)"
)


# What a report says under its list of checkpoints when they ran under several executions.
EXECUTION_NOTE = (
    "\nEach checkpoint is rolled out under every execution; a row's `[how]` names it where it is not ACT's "
    "temporal ensembling with k = 0.01 (`ensemble:K`: weights exp(-K i), i = 0 for the oldest prediction; "
    "`every:N`: the predicted chunk executed open loop, a new one every N steps; `chunk`: a new one when the "
    "last has run out).\n"
)


def parse_execution(spec: str) -> dict:
    """An --execution value as `checkpoint_rollouts`' keyword arguments, or SystemExit naming the value."""
    name, _, value = spec.partition(":")
    try:
        if name == "ensemble":
            return {"temporal_ensemble": True, "ensemble_k": float(value) if value else 0.01}
        if name == "every" and value:
            return {"temporal_ensemble": False, "query_every": int(value)}
        if name == "chunk" and not value:
            return {"temporal_ensemble": False, "query_every": None}
    except ValueError:
        pass
    raise SystemExit(f"--execution {spec!r}: expected 'ensemble', 'ensemble:K', 'every:N' or 'chunk'")


def per_checkpoint(fn, jobs: list[tuple], workers: int) -> list:
    """`fn(*job)` for every job, in `workers` spawned processes when more than one (fn returns plain
    values, so that a worker can hand them back)."""
    if workers <= 1:
        return [fn(*job) for job in jobs]
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return pool.starmap(fn, jobs)


def training_episodes(ckpt: dict, count: int):
    """(a task environment, the first `count` training episodes) of a loaded checkpoint's data, rebuilt from
    its config (the cache serves it). Close `env.scene` when done."""
    from rocoda_torch.eval.train import build_dataset, trained_config
    from rocoda_torch.sim.task_env import TaskEnv
    from rocoda_torch.sim.tasks import make_task

    info = ckpt["data"]
    cfg = trained_config(ckpt)
    episodes = list(build_dataset(cfg, progress=False).episodes)[:count]
    env = TaskEnv(make_task(info["task"], **info["task_config"]), action_kind=info["action_kind"])
    return env, episodes


def gripper_column(env, arm: str) -> int:
    """The column of `arm`'s gripper command in the environment's actions (> 0 closes)."""
    return list(env.arms).index(arm) * env.dims_per_arm + env.dims_per_arm - 1
