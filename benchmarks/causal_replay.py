"""Are counterfactuals causally right? Replay the source's actions of each phase from the counterfactual
state at the phase's start and check that the phase's subtask is still achieved, for the inferred causal
graphs and for a deliberately wrong spec (the grasp target declared independent while the arm reaches it)."""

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

SUBTASK_OF_PHASE = {0: "grasp_green", 1: "stack_green", 2: "grasp_blue", 3: "stack_blue"}


def subtask_kept(env, source, states, k, phases) -> bool:
    s, _ = phases.phases[source.name]["robot0"].span(k)
    signal = SUBTASK_OF_PHASE[k]
    on = np.flatnonzero(source.datagen.subtask_term_signals[signal][s:]) + s
    env.set_state(states[s])
    for a in source.actions[s : int(on[0]) + 3]:
        env.step(a)
    return bool(env.signals()[signal])


def rates(cr: CausalResample, demos, seed: int) -> tuple[dict[int, float], int]:
    out, _ = cr.generate(demos, seed=seed)
    env, phases = cr.bound.env, cr.phase_table
    kept = {k: [] for k in SUBTASK_OF_PHASE}
    for ep in out:
        src = demos[ep.provenance.source_demo]
        for k in SUBTASK_OF_PHASE:
            kept[k].append(subtask_kept(env, src, ep.states, k, phases))
    return {k: float(np.mean(v)) for k, v in kept.items()}, len(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    num_demos, per_episode = (6, 2) if args.quick else (10, 10)
    demos, _ = collect_expert_demos("stack_three", num_demos, seed=0, cameras=())
    good = CausalResample(num_per_episode=per_episode).prepare(demos)
    spec = good.graphs.to_spec()
    spec["robot0"][0] = [["robot0"], ["cube_green"]]  # wrong: green is what the arm reaches for
    bad = CausalResample(spec, num_per_episode=per_episode).prepare(demos)
    good_rates, n_good = rates(good, demos, 0)
    bad_rates, _ = rates(bad, demos, 0)
    source_rates, _ = rates(
        CausalResample({"robot0": [[list(good.graphs.entities)]] * 5}, num_per_episode=1).prepare(demos),
        demos,
        0,
    )
    rows = [
        [
            k,
            SUBTASK_OF_PHASE[k],
            f"{100 * source_rates[k]:.0f}%",
            f"{100 * good_rates[k]:.1f}%",
            f"{100 * bad_rates[k]:.1f}%",
        ]
        for k in SUBTASK_OF_PHASE
    ]
    body = (
        f"stack_three, {num_demos} expert demos, {n_good} counterfactual episodes per spec. Each cell: the "
        "share of counterfactual episodes in which replaying the source's actions of the phase from the "
        "counterfactual state at its start still achieves the phase's subtask. 'source' resamples nothing "
        "(every entity declared dependent): the replay of the recorded demo itself.\n\n"
        + table(
            ["phase", "subtask", "source", "inferred graphs", "wrong spec (green independent in phase 0)"],
            rows,
        )
        + "\n\nTarget: the inferred graphs keep >= 90 % of the source rate; the wrong spec is caught in "
        "phase 0."
    )
    bar_chart(
        "causal_replay",
        f"Counterfactual replay: share of {n_good} episodes whose phase replay still achieves the subtask",
        [
            (
                f"phase {k}: {SUBTASK_OF_PHASE[k]}",
                [
                    ("source (nothing resampled)", 100 * source_rates[k]),
                    ("inferred graphs", 100 * good_rates[k]),
                    ("wrong spec (green independent)", 100 * bad_rates[k]),
                ],
            )
            for k in SUBTASK_OF_PHASE
        ],
        "%",
        "stack_three; regenerate with python benchmarks/causal_replay.py",
    )
    body += "\n\n![replay success by phase and spec](../images/causal_replay.png)"
    good_min = min(good_rates[k] / max(source_rates[k], 1e-9) for k in SUBTASK_OF_PHASE)
    report(
        "causal_replay",
        "Counterfactual replay check",
        body,
        {"kept_vs_source_min": good_min, "wrong_spec_phase0_kept": bad_rates[0]},
        args.quick,
    )


if __name__ == "__main__":
    main()
