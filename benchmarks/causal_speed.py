"""CausalResample speed: validated counterfactual states per second on one core (no rendering), beside the
bare cost of what validation must do per state (set the state, mj_forward, scan contacts)."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import time

import mujoco
import numpy as np
from _report import pin_to_one_core, report, table

from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample


def bare_per_state(model: mujoco.MjModel, states: np.ndarray, repeats: int) -> float:
    """Seconds per state of plain set-state + mj_forward + a numpy pass over the contacts."""
    d = mujoco.MjData(model)
    nq = model.nq
    start = time.perf_counter()
    for _ in range(repeats):
        for s in states:
            d.time = s[0]
            d.qpos[:] = s[1 : 1 + nq]
            d.qvel[:] = s[1 + nq :]
            mujoco.mj_forward(model, d)
            n = d.ncon
            _ = (d.contact.geom[:n], d.contact.dist[:n] < -1e-3)
    return (time.perf_counter() - start) / (repeats * len(states))


def ours_per_state(cr: CausalResample, states: np.ndarray, repeats: int) -> float:
    validator = cr.bound.sampler.validator
    labels = np.full(len(validator.scene.entities) + 1, -1)
    labels[1] = 0  # one resampled object, as in a real check
    start = time.perf_counter()
    for _ in range(repeats):
        for s in states:
            validator.contacts_ok(s, labels)
    return (time.perf_counter() - start) / (repeats * len(states))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    pinned = pin_to_one_core()
    num_demos, per_episode = (6, 2) if args.quick else (10, 10)
    demos, _ = collect_expert_demos("stack_three", num_demos, seed=0, cameras=())

    cr = CausalResample(num_per_episode=per_episode).prepare(demos)
    start = time.perf_counter()
    out, stats = cr.generate(demos, seed=0)
    elapsed = time.perf_counter() - start
    total_states = sum(len(e) for e in out)
    resampled_states = sum(
        len({t for a in e.provenance.params["assignments"] for t in range(a["start"], a["end"])}) for e in out
    )
    states_per_s = resampled_states / elapsed

    online = CausalResample(mode="online").prepare(demos)
    rng = np.random.default_rng(0)
    n_windows = 300 if args.quick else 2000
    picks = [
        (demos.names[i % num_demos], int(rng.integers(3, len(demos[i % num_demos]))))
        for i in range(n_windows)
    ]
    start = time.perf_counter()
    for i, (name, t) in enumerate(picks):
        online.sample(name, [t - 3, t - 2, t - 1, t], seed=0, epoch=0, index=i)
    window_s = (time.perf_counter() - start) / n_windows

    probe = np.concatenate([e.states for e in list(demos)[:3]])
    repeats = 2 if args.quick else 10
    bare = bare_per_state(cr.bound.env.model, probe, repeats)
    ours = ours_per_state(cr, probe, repeats)

    rows = [
        ["episode mode: counterfactual episodes", f"{len(out)}", ""],
        ["  states with a resampled partition", f"{resampled_states:,} of {total_states:,}", ""],
        ["  validated states / s", f"{states_per_s:,.0f}", "target >= 5,000"],
        ["online mode: 4-frame windows / s", f"{1 / window_s:,.0f}", f"{4 / window_s:,.0f} states / s"],
        ["contact check per state (ours)", f"{1e6 * ours:.1f} us", ""],
        ["bare set-state + mj_forward + contact scan", f"{1e6 * bare:.1f} us", ""],
        ["ours / bare", f"{ours / bare:.2f}", "target <= 2"],
    ]
    phase_rows = [
        [
            r["phases"]["robot0"],
            r["draws"],
            r["accepted"],
            f"{100 * r['rejection_rate']:.1f}%",
            ", ".join(f"{k}: {v}" for k, v in r["rejected"].items()) or "-",
            r["kept_from_source"],
        ]
        for r in stats.table(("robot0",))
    ]
    body = (
        f"stack_three, {num_demos} expert source demos, {per_episode} counterfactual episodes each, inferred "
        f"causal graphs; one process, {pinned}, no rendering. Every accepted draw is checked at every frame "
        "for penetration and once per phase segment for settling (40 physics steps).\n\n"
        + table(["measure", "value", "note"], rows)
        + "\n\nDonor draws per phase (episode mode):\n\n"
        + table(
            ["phase", "draws", "accepted", "rejection rate", "rejected by", "kept from source"], phase_rows
        )
        + "\n\nFor comparison, the paper authors' alpha package (`rocoda` 0.1.1) makes 8.3 counterfactual "
        "states/s on this kind of machine, nearly all of it rendering two shadowed 84x84 views per state "
        "through robosuite (see shared machine notes); it does no physical validation."
    )
    report(
        "causal_speed",
        "CausalResample speed",
        body,
        {"validated_states_per_s": states_per_s, "forward_ratio_vs_bare": ours / bare},
        args.quick,
    )


if __name__ == "__main__":
    main()
