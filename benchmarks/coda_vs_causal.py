"""The paper's CoDA baseline against CausalResample on the same source demos: counterfactual states per
second, and how many of them are physically impossible, judged from the states alone with plain MuJoCo
calls (an object sunk more than 3 mm into anything, or an object moving further in one step than any object
does in the source demos)."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import time

import mujoco
import numpy as np
from _plot import bar_chart
from _report import pin_to_one_core, report, table

from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample

PENETRATION = 3e-3


def positions(env, states: np.ndarray) -> np.ndarray:
    s = np.atleast_2d(states)
    return np.stack([s[:, 1 + env.scene.object_qpos_slice(o).start :][:, :3] for o in env.objects], axis=1)


def judge(env, sources, episodes) -> tuple[float, float]:
    """(share of changed states with a resampled object sunk > 3 mm into anything, share of steps where
    some object moves further than the sources' largest step)."""
    model = env.model
    data = mujoco.MjData(model)
    bound = max(
        float(np.linalg.norm(np.diff(positions(env, e.states), axis=0), axis=-1).max()) for e in sources
    )
    bodies = {o: model.body(env.scene.entities[env.scene.entity_names.index(o)].body).id for o in env.objects}
    sunk = changed = jumps = steps = 0
    for ep in episodes:
        src = np.asarray(sources[ep.provenance.source_demo].states)
        moved_steps = np.linalg.norm(np.diff(positions(env, ep.states), axis=0), axis=-1).max(axis=1)
        jumps += int(np.sum(moved_steps > bound))
        steps += len(moved_steps)
        for t, state in enumerate(ep.states):
            resampled = {
                bodies[o]
                for o in env.objects
                if not np.array_equal(
                    state[1:][env.scene.object_qpos_slice(o)], src[t][1:][env.scene.object_qpos_slice(o)]
                )
            }
            if not resampled:
                continue
            changed += 1
            data.qpos[:] = state[1 : 1 + model.nq]
            mujoco.mj_forward(model, data)
            for c in data.contact[: data.ncon]:
                b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
                if -c.dist > PENETRATION and (b1 in resampled or b2 in resampled):
                    sunk += 1
                    break
    return sunk / max(changed, 1), jumps / max(steps, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    pinned = pin_to_one_core()
    demos, _ = collect_expert_demos("stack_three", 6 if args.quick else 10, seed=0, cameras=())
    per_episode = 2 if args.quick else 8
    rows, results, chart = [], {}, {"bad": [], "jump": []}
    for label, kwargs in (
        ("CausalResample", {}),
        ("CoDA (validate=False, coherent=False)", {"validate": False, "coherent": False}),
    ):
        transform = CausalResample(num_per_episode=per_episode, **kwargs).prepare(demos)
        start = time.perf_counter()
        out, _ = transform.generate(demos, seed=0)
        elapsed = time.perf_counter() - start
        states = sum(len(e) for e in out)
        sunk, jumps = judge(transform.bound.env, demos, out)
        rows.append([label, f"{states / elapsed:,.0f}", f"{100 * sunk:.2f} %", f"{100 * jumps:.2f} %"])
        chart["bad"].append((label.split(" ")[0], 100 * sunk))
        chart["jump"].append((label.split(" ")[0], 100 * jumps))
        key = "coda" if "CoDA" in label else "causal"
        results[f"{key}_states_per_s"] = states / elapsed
        results[f"{key}_interpenetrating_share"] = sunk
        results[f"{key}_teleport_share"] = jumps
    body = (
        f"stack_three, {len(demos)} expert source demos (seed 0), {per_episode} counterfactual episodes per "
        f"demo in episode mode with the inferred causal graphs; one process, {pinned}. 'sunk' counts the "
        "counterfactual states (those with a resampled object) where a resampled object is more than 3 mm "
        "inside anything; 'teleports' counts the steps where some object moves further than the largest "
        "one-step move of any object in the source demos (CausalResample's own cuts, where a partition "
        "returns to the source's pose at a phase boundary, included: the Dataset never serves a window "
        "across them). Both judged with plain MuJoCo calls, not with the library's validator.\n\n"
        + table(["method", "states / s", "sunk > 3 mm", "teleports"], rows)
    )
    bar_chart(
        "coda_vs_causal",
        "CoDA against CausalResample on stack_three: physically impossible counterfactual states",
        [
            ("states with an object sunk > 3 mm", chart["bad"]),
            ("steps where an object teleports", chart["jump"]),
        ],
        "%",
        "Regenerate with python benchmarks/coda_vs_causal.py",
    )
    body += "\n\n![share of impossible states](../images/coda_vs_causal.png)"
    report("coda_vs_causal", "CoDA baseline against CausalResample", body, results, args.quick)


if __name__ == "__main__":
    main()
