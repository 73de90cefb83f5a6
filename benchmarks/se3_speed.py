"""SE3Retarget: generation success per built-in task from 10 expert source demos, and attempted trials per
second on one core (no rendering) beside the bare physics cost of the same number of control steps."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import time
from collections import Counter

import mujoco
import numpy as np
from _plot import bar_chart
from _report import pin_to_one_core, report, table

from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.sim.tasks import TASKS
from rocoda_torch.transforms.se3_retarget import SE3Retarget


def bare_physics_seconds(model: mujoco.MjModel, states: np.ndarray, substeps: int, steps: int) -> float:
    """Time of `steps` control steps of plain mj_step on the same model, measured from the recorded
    states of the trials (the same contacts as the trials had), with the actuators holding the joints."""
    d = mujoco.MjData(model)
    nq = model.nq
    held = [(a, model.jnt_qposadr[model.actuator_trnid[a, 0]]) for a in range(model.nu)]
    start = time.perf_counter()
    for state in states:
        d.qpos[:] = state[1 : 1 + nq]
        d.qvel[:] = state[1 + nq :]
        for a, q in held:
            d.ctrl[a] = d.qpos[q]
        mujoco.mj_step(model, d, nstep=substeps)
    return (time.perf_counter() - start) * steps / len(states)


def timed_trials(r, attempts: int, demos) -> tuple[list, float, float]:
    """Trials (0, i) for i < attempts of a Retargeter: the trials, their time, and the bare mj_step time of
    the same number of control steps (from the successful trials' recorded states)."""
    start = time.perf_counter()
    trials = [r.attempt(0, i) for i in range(attempts)]
    elapsed = time.perf_counter() - start
    steps = sum(t.steps for t in trials)
    kept = [t.episode.states for t in trials if t.success]
    # With no success, the source demos' states stand in (the same scene, the same kinds of contact).
    recorded = np.concatenate(kept or [np.asarray(ep.states) for ep in demos])
    return trials, elapsed, bare_physics_seconds(r.env.model, recorded, r.env.substeps, steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    pinned = pin_to_one_core()
    attempts = 10 if args.quick else 50
    tasks = ["stack_three"] if args.quick else sorted(TASKS)
    rows, results, chart = [], {}, {"rate": [], "speed": []}
    # The insertion tasks also without action noise: MimicGen's default noise (0.05 of the delta scale, about
    # 2.5 mm a step) is of the order of their 3-4 mm clearances.
    runs = [(name, {}) for name in tasks]
    if not args.quick:
        tight = [name for name in ("coffee", "three_piece_assembly") if name in tasks]
        runs += [(name, {"action_noise": 0.0}) for name in tight]
    sources = {}
    for name, extra in runs:
        if name not in sources:
            sources[name], _ = collect_expert_demos(name, 10, seed=0, cameras=())
        demos = sources[name]
        se3 = SE3Retarget(attempts, mode="attempts", **extra)
        label = name + "".join(f" ({k} {v})" for k, v in extra.items())
        suffix = "_noise0" if extra else ""
        r = se3.retargeter(demos)
        trials, elapsed, bare = timed_trials(r, attempts, demos)
        steps = sum(t.steps for t in trials)
        wins = sum(t.success for t in trials)
        causes = Counter(t.cause for t in trials if not t.success)
        rows.append(
            [
                label,
                f"{wins}/{attempts}",
                f"{100 * wins / attempts:.0f}%",
                f"{attempts / elapsed:.2f}",
                f"{steps / attempts:.0f}",
                f"{elapsed / bare:.2f}",
                "; ".join(f"{c} x{n}" for c, n in causes.most_common()) or "-",
            ]
        )
        chart["rate"].append((label, 100 * wins / attempts))
        chart["speed"].append((label, attempts / elapsed))
        results[f"se3_success_{name}{suffix}"] = wins / attempts
        if name == "stack_three" and not extra:
            results["trials_per_s"] = attempts / elapsed
            results["physics_ratio_vs_bare"] = elapsed / bare
            results["success_rate"] = wins / attempts
    body = (
        f"10 expert source demos per task (seed 0), {attempts} attempted trials each (seeds (0, i)), delta "
        f"end-effector actions, default settings (nearest-object source selection among the top 3, one "
        f"source demo per trial, boundary offsets 10-20 steps, action noise 0.05); one process, {pinned}, "
        "no rendering. 'ours / bare physics' is the time of the trials over the time of plain `mj_step` for "
        "the same number of control steps on the same model, started from the trials' recorded states.\n\n"
        + table(
            ["task", "successes", "rate", "trials / s", "steps / trial", "ours / bare physics", "failures"],
            rows,
        )
        + "\n\nTargets on stack_three: >= 5 trials/s per core, within 2x of bare physics. For comparison, on "
        "this kind of machine NVIDIA MimicGen on robosuite 1.4.1 Stack (two cubes, its core settings) "
        "succeeded in 93 % of 30 attempts at 2.4 s per attempted trial without cameras (shared machine "
        "notes); MimicGen users report 20-30 % success on hard tasks as normal."
    )
    mimicgen = "NVIDIA MimicGen, robosuite Stack"
    bar_chart(
        "se3_speed",
        f"SE3Retarget: {attempts} attempted trials per task, 10 source demos, one core, no rendering",
        [
            ("success rate", [*chart["rate"], (mimicgen, 93.0)]),
            ("attempted trials per second", [*chart["speed"], (mimicgen, 1 / 2.4)]),
        ],
        ["%", "/s"],
        "Regenerate with python benchmarks/se3_speed.py",
    )
    body += "\n\n![success rate and trials per second by task](../images/se3_speed.png)"
    report("se3_speed", "SE3Retarget generation", body, results, args.quick)


if __name__ == "__main__":
    main()
