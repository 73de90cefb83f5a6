"""Scripted-expert success rate per built-in task over randomised initial states (seeds (0, i))."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import time

import numpy as np
from _report import report, table

from rocoda_torch.sim.record import record_expert
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import TASKS, make_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="5 initial states per task instead of 50")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    n = 5 if args.quick else 50
    rows, results = [], {}
    # Every task at its default placement, and the tasks with MimicGen-style ranges at the wider D1 too.
    runs = [(name, {}) for name in sorted(TASKS)]
    runs += [(name, {"placement": "D1"}) for name in sorted(TASKS) if "placement" in make_task(name).config()]
    for name, config in runs:
        env = TaskEnv(make_task(name, **config))
        wins, lengths, failed = 0, [], []
        start = time.perf_counter()
        for i in range(n):
            attempt = record_expert(env, seed=args.seed, index=i)
            wins += attempt.success
            lengths.append(len(attempt.episode))
            if not attempt.success:
                failed.append(i)
        elapsed = time.perf_counter() - start
        rate = wins / n
        label = name + "".join(f" ({k} {v})" for k, v in config.items())
        results[f"expert_success_{name}" + "".join(f"_{v.lower()}" for v in config.values())] = rate
        rows.append(
            [
                label,
                f"{wins}/{n}",
                f"{100 * rate:.0f}%",
                f"{np.mean(lengths):.0f}",
                f"{elapsed / n:.2f}",
                ", ".join(map(str, failed)) or "-",
            ]
        )
        env.scene.close()
    body = (
        f"Initial states drawn from each task's placement ranges with seeds ({args.seed}, i), i < {n}; "
        "an attempt succeeds when the task's success check holds at the end of the episode.\n\n"
        + table(["task", "successes", "rate", "mean steps", "s per attempt", "failed indices"], rows)
        + "\n\nTarget: >= 95 % per task at its default placement (D1 rows: the wider ranges, no target)."
    )
    report("expert_success", "Scripted expert success", body, results, args.quick)


if __name__ == "__main__":
    main()
