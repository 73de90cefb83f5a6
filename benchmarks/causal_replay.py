"""Are counterfactuals causally right? Replay the source's actions of each phase from the counterfactual
state at the phase's start and check that the phase's subtask is still achieved, for the inferred causal
graphs and for a deliberately wrong spec (the grasp target declared independent while the arm reaches it).
Tasks: stack_three, coffee and three_piece_assembly (the quick run: stack_three only)."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse

import numpy as np
from _plot import bar_chart
from _report import report, table

from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample

# Per task: the signal that each checked phase's replay must reach, and the entity the arm reaches for in
# phase 0 (declared independent there by the wrong spec).
TASK_PHASES = {
    "stack_three": ({0: "grasp_green", 1: "stack_green", 2: "grasp_blue", 3: "stack_blue"}, "cube_green"),
    # Phase 2 (hand from the holder to the lid) ends without a signal; its replay runs on to the lid closing.
    "coffee": ({0: "grasp", 1: "insert", 2: "lid_closed"}, "coffee_pod"),
    "three_piece_assembly": ({0: "grasp_1", 1: "insert_1", 2: "grasp_2", 3: "insert_2"}, "piece_1"),
}


def subtask_kept(env, source, states, k, signal, phases) -> bool:
    s, _ = phases.phases[source.name]["robot0"].span(k)
    on = np.flatnonzero(source.datagen.subtask_term_signals[signal][s:]) + s
    env.set_state(states[s])
    for a in source.actions[s : int(on[0]) + 3]:
        env.step(a)
    return bool(env.signals()[signal])


def rates(cr: CausalResample, demos, seed: int, subtasks: dict[int, str]) -> tuple[dict[int, float], int]:
    out, _ = cr.generate(demos, seed=seed)
    env, phases = cr.bound.env, cr.phase_table
    kept = {k: [] for k in subtasks}
    for ep in out:
        src = demos[ep.provenance.source_demo]
        for k, signal in subtasks.items():
            kept[k].append(subtask_kept(env, src, ep.states, k, signal, phases))
    return {k: float(np.mean(v)) for k, v in kept.items()}, len(out)


def replay_task(task: str, num_demos: int, per_episode: int) -> tuple[list, dict, dict, dict, int]:
    subtasks, target = TASK_PHASES[task]
    demos, _ = collect_expert_demos(task, num_demos, seed=0, cameras=())
    good = CausalResample(num_per_episode=per_episode).prepare(demos)
    spec = good.graphs.to_spec()
    others = [[e] for e in good.graphs.entities if e not in ("robot0", target)]
    spec["robot0"][0] = [["robot0"], [target], *others]  # wrong: the target is what the arm reaches for
    bad = CausalResample(spec, num_per_episode=per_episode).prepare(demos)
    good_rates, n_good = rates(good, demos, 0, subtasks)
    bad_rates, _ = rates(bad, demos, 0, subtasks)
    everything = [[list(good.graphs.entities)]] * good.phase_table.counts["robot0"]
    source_rates, _ = rates(
        CausalResample({"robot0": everything}, num_per_episode=1).prepare(demos), demos, 0, subtasks
    )
    rows = [
        [
            task,
            k,
            signal,
            f"{100 * source_rates[k]:.0f}%",
            f"{100 * good_rates[k]:.1f}%",
            f"{100 * bad_rates[k]:.1f}%",
        ]
        for k, signal in subtasks.items()
    ]
    return rows, source_rates, good_rates, bad_rates, n_good


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    num_demos, per_episode = (6, 2) if args.quick else (10, 10)
    tasks = ["stack_three"] if args.quick else list(TASK_PHASES)
    rows, results, groups, counts = [], {}, [], []
    for task in tasks:
        task_rows, source_rates, good_rates, bad_rates, n_good = replay_task(task, num_demos, per_episode)
        rows += task_rows
        counts.append(f"{task}: {n_good}")
        subtasks = TASK_PHASES[task][0]
        groups += [
            (
                f"{task} phase {k}: {signal}",
                [
                    ("source (nothing resampled)", 100 * source_rates[k]),
                    ("inferred graphs", 100 * good_rates[k]),
                    ("wrong spec (target independent)", 100 * bad_rates[k]),
                ],
            )
            for k, signal in subtasks.items()
        ]
        good_min = min(good_rates[k] / max(source_rates[k], 1e-9) for k in subtasks)
        suffix = "" if task == "stack_three" else f"_{task}"
        results[f"kept_vs_source_min{suffix}"] = good_min
        results[f"wrong_spec_phase0_kept{suffix}"] = bad_rates[0]
    body = (
        f"{num_demos} expert demos per task; counterfactual episodes per spec: {', '.join(counts)}. "
        "Each cell: the share of counterfactual episodes in which replaying the source's actions of the "
        "phase from the counterfactual state at its start still achieves the phase's subtask. 'source' "
        "resamples nothing (every entity declared dependent): the replay of the recorded demo itself. "
        "The wrong spec declares the arm's phase-0 target (stack_three: cube_green; coffee: coffee_pod; "
        "three_piece_assembly: piece_1) independent in phase 0.\n\n"
        + table(["task", "phase", "subtask", "source", "inferred graphs", "wrong spec (phase 0)"], rows)
        + "\n\nTarget: the inferred graphs keep >= 90 % of the source rate; the wrong spec is caught in "
        "phase 0."
    )
    bar_chart(
        "causal_replay",
        "Counterfactual replay: share of episodes whose phase replay still achieves the subtask",
        groups,
        "%",
        f"{', '.join(tasks)}; regenerate with python benchmarks/causal_replay.py",
    )
    body += "\n\n![replay success by phase and spec](../images/causal_replay.png)"
    report("causal_replay", "Counterfactual replay check", body, results, args.quick)


if __name__ == "__main__":
    main()
