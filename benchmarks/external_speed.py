"""rocoda-torch on files recorded by robosuite 1.5.2 itself (Stack, two 84x84 cameras): counterfactual
states validated and rendered per second, SE3Retarget trials per second and success beside bare physics,
and how closely a re-render of the recorded states matches the recorded frames."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import tempfile
import time
from collections import Counter
from pathlib import Path

import mujoco
import numpy as np
from _plot import bar_chart
from _report import pin_to_one_core, report, table
from se3_speed import timed_trials

from rocoda_torch.datasets.frame_cache import build_frame_cache
from rocoda_torch.io import read_robomimic
from rocoda_torch.sim.boundary import SimOptions, make_env
from rocoda_torch.transforms import CausalResample, SE3Retarget

FIXTURES = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "robosuite"
CAMERAS = ("agentview", "robot0_eye_in_hand")
ALPHA_STATES_PER_S = 8.3  # the paper authors' rocoda 0.1.1 on this kind of file and machine
MIMICGEN_TRIALS_PER_S = 1 / 2.4  # NVIDIA MimicGen, robosuite 1.4.1 Stack, no cameras, 93 % success


def counterfactual_rate(episodes, per_episode: int) -> tuple[object, dict[str, float]]:
    """The counterfactual episodes, and: states validated per second (the episode stage alone), rendered
    per second (both cameras), and both together; with the acceptance share of the draws."""
    start = time.perf_counter()
    transform = CausalResample(num_per_episode=per_episode)
    out, stats = transform.generate(episodes)
    validated = time.perf_counter()
    env = transform.bound.env
    states = 0
    for ep in out:
        for state in ep.states:
            env.set_render_state(state)
            for cam in CAMERAS:
                env.scene.render(cam, 84, 84)
            states += 1
    rendered = time.perf_counter()
    draws = sum(stats.draws.values())
    return out, {
        "states": states,
        "validated_per_s": states / (validated - start),
        "rendered_per_s": states / (rendered - validated),
        "both_per_s": states / (rendered - start),
        "accepted": sum(stats.accepted.values()) / max(draws, 1),
    }


def on_all_cores(cores: set[int], fn, *args):
    """fn(*args) with this process (and the workers it spawns) free to use every core of `cores`."""
    pinned = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    if pinned is not None:
        os.sched_setaffinity(0, cores)
    try:
        return fn(*args)
    finally:
        if pinned is not None:
            os.sched_setaffinity(0, pinned)


def parallel_render_rate(counterfactuals, workers: int, sim: SimOptions | None = None) -> float:
    """States/s of the Dataset's frame cache (both 84x84 cameras) rendered by `workers` processes, their
    start (spawn, imports, the scene) included."""
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        build_frame_cache(counterfactuals, Path(folder), CAMERAS, (84, 84), sim=sim, num_workers=workers)
        return counterfactuals.total_samples / (time.perf_counter() - start)


def parallel_trial_rate(episodes, attempts: int, workers: int) -> tuple[float, list]:
    """SE3 trials/s of `SE3Retarget.generate` on `workers` processes, their start included, and its demos
    (the successes in trial order)."""
    start = time.perf_counter()
    demos, _ = SE3Retarget(attempts, mode="attempts").generate(episodes, num_workers=workers)
    return attempts / (time.perf_counter() - start), list(demos)


def rerender(episodes, env) -> tuple[float, float]:
    """Mean |re-render - recorded| over every 5th recorded state and both cameras, grey levels 0-255:
    the whole frame, and without the floor plane's pixels."""
    floor = env.model.geom("floor").id
    whole, off_floor = [], []
    for ep in episodes:
        for t in range(0, len(ep), 5):
            env.set_render_state(np.asarray(ep.states)[t])
            for cam in CAMERAS:
                render = env.scene.render(cam, 84, 84).astype(np.float64)[::-1]  # robosuite's are flipped
                seg = env.scene.render(cam, 84, 84, segmentation=True)[::-1, :, 0]
                diff = np.abs(render - np.asarray(ep.obs[f"{cam}_image"][t], dtype=np.float64)).mean(axis=-1)
                whole.append(diff.mean())
                off_floor.append(diff[seg != floor].mean())
    return float(np.mean(whole)), float(np.mean(off_floor))


def render_breakdown(episodes, env, frames: int) -> list[list[str]]:
    """Where the rendering time goes: states/s for both cameras with parts of robosuite's visual setup
    left out, and how far each variant's frames are from the full render (grey levels 0-255)."""
    m, scene = env.model, env.scene
    states = np.concatenate([np.asarray(ep.states) for ep in episodes])
    picks = states[np.linspace(0, len(states) - 1, frames).astype(int)]
    floor = (
        m.material("floorplane").id if "floorplane" in {m.material(i).name for i in range(m.nmat)} else None
    )

    def run() -> tuple[float, np.ndarray]:
        scene.close()  # a fresh context: mesh uploads and settings take effect
        env.set_render_state(picks[0])
        scene.render(CAMERAS[0], 84, 84)
        out = []
        start = time.perf_counter()
        for state in picks:
            env.set_render_state(state)
            out.append([scene.render(cam, 84, 84) for cam in CAMERAS])
        return len(picks) / (time.perf_counter() - start), np.asarray(out, dtype=np.float64)

    full_rate, full = run()
    rows = [["as recorded (reflective floor, 4x multisampling, visual meshes)", f"{full_rate:.1f}", "0"]]
    variants = []
    if floor is not None and m.mat_reflectance[floor] > 0:
        variants.append(("floor reflection off", lambda on: m.mat_reflectance.__setitem__(floor, on)))
    samples = int(m.vis.quality.offsamples)
    variants.append(("no multisampling", lambda on: setattr(m.vis.quality, "offsamples", on)))
    # A geom of alpha 0 is left out of the scene: the meshes go, every other geom is still drawn.
    meshes = np.flatnonzero(m.geom_type == mujoco.mjtGeom.mjGEOM_MESH)
    alpha = m.geom_rgba[meshes, 3].copy()
    hide = "mesh geoms hidden (every other geom drawn)"
    variants.append((hide, lambda on: m.geom_rgba.__setitem__((meshes, 3), alpha if on else 0.0)))
    saved = {"floor reflection off": float(m.mat_reflectance[floor]) if floor is not None else 0.0}
    saved["no multisampling"] = samples
    saved[hide] = 1
    for label, setter in variants:
        setter(0)
        rate, frames_ = run()
        setter(saved[label])
        rows.append([label, f"{rate:.1f}", f"{np.abs(frames_ - full).mean():.2f}"])
    scene.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    workers = len(cores)
    pinned = pin_to_one_core()
    robots = ["panda"] if args.quick else ["panda", "ur5e"]
    attempts = 10 if args.quick else 50
    per_episode = 1 if args.quick else 4
    rows, results, chart = [], {}, {"cf": [], "se3": []}
    breakdown = []
    worst_drift = 0.0
    for robot in robots:
        episodes = read_robomimic(FIXTURES / f"stack_{robot}.hdf5")
        env = make_env(episodes)
        diff, diff_off_floor = rerender(episodes, env)
        if robot == "panda":
            breakdown = render_breakdown(episodes, env, 10 if args.quick else 40)
        counterfactuals, cf = counterfactual_rate(episodes, per_episode)
        faces = int(env.model.nmeshface)
        r = SE3Retarget(attempts, mode="attempts").retargeter(episodes.without_frames())
        trials, elapsed, bare, drift = timed_trials(r, attempts)
        worst_drift = max(worst_drift, drift)
        wins = sum(t.success for t in trials)
        causes = Counter(t.cause for t in trials if not t.success)
        # The same trials under MimicGen's rule (success at any step, the task need not hold at the end).
        any_step = SE3Retarget(attempts, mode="attempts", require_final_success=False)
        r_any = any_step.retargeter(episodes.without_frames())
        wins_any = sum(r_any.attempt(0, i).success for i in range(attempts))
        render_all = on_all_cores(cores, parallel_render_rate, counterfactuals, workers)
        fast = SimOptions(reflections=False)
        render_fast = on_all_cores(cores, parallel_render_rate, counterfactuals, workers, fast)
        # More trials on the pool than in this process: each worker's start (spawn, imports, the scene and
        # its inferred signals, some seconds) is paid once, as in a real generation run.
        se3_all, demos_all = on_all_cores(cores, parallel_trial_rate, episodes, 4 * attempts, workers)
        mine = [t.episode for t in trials if t.success]
        assert len(demos_all) >= len(mine) and all(
            np.array_equal(np.asarray(a.states), np.asarray(b.states))
            for a, b in zip(mine, demos_all[: len(mine)], strict=True)
        ), "the trials' demos must not depend on the number of processes"
        rows.append(
            [
                f"Stack, {robot} ({len(episodes)} demos)",
                f"{cf['both_per_s']:.1f}",
                f"{cf['validated_per_s']:.0f} ({cf['states']} states, {100 * cf['accepted']:.0f}% of draws "
                f"accepted)",
                f"{cf['rendered_per_s']:.1f} ({faces // 1000}k mesh faces)",
                f"{render_all:.1f}",
                f"{render_fast:.1f}",
                f"{attempts / elapsed:.2f}",
                f"{se3_all:.2f}",
                f"{wins}/{attempts} ({100 * wins / attempts:.0f}%); at any step {wins_any}/{attempts}",
                f"{elapsed / bare:.2f}",
                f"{diff:.2f} ({diff_off_floor:.2f} off the floor)",
                "; ".join(f"{c} x{n}" for c, n in causes.most_common()) or "-",
            ]
        )
        chart["cf"].append((robot, cf["both_per_s"]))
        chart["se3"].append((robot, attempts / elapsed))
        if robot == "panda":
            results.update(
                cf_rendered_states_per_s=cf["both_per_s"],
                se3_trials_per_s=attempts / elapsed,
                cf_rendered_states_per_s_all_cores=render_all,
                cf_rendered_states_per_s_all_cores_noreflect=render_fast,
                se3_trials_per_s_all_cores=se3_all,
                se3_success_rate=wins / attempts,
                se3_success_rate_any_step=wins_any / attempts,
                se3_physics_ratio_vs_bare=elapsed / bare,
                rerender_mean_abs_diff=diff,
            )
    body = (
        "Files recorded by robosuite 1.5.2 (mujoco 3.3.7) with scripts/record_robosuite_fixture.py "
        "(tests/fixtures/robosuite), read and simulated here from each demo's own model_file with mujoco "
        f"{__import__('mujoco').__version__}; one process, {pinned}, but for the columns of {workers} "
        f"processes: the counterfactual states' frames rendered into a Dataset frame cache by {workers} "
        f"worker processes (`num_build_workers={workers}`), and {4 * attempts} trials of "
        f"`SE3Retarget.generate(num_workers={workers})`, each timed from its workers' start (spawn, "
        "imports, scene) to the last result; the pool's demos are those of the trials run in this process "
        "(checked, array for array). 'No reflections' is the same frame cache built with "
        "`SimOptions(reflections=False)`, the mirror pass of the reflective materials left out.\n\n"
        f"- counterfactual states / s: CausalResample in episode mode, {per_episode} counterfactuals per "
        "demo, every state validated in MuJoCo (contacts, fixture penetration, settling) and rendered for "
        "both 84x84 cameras, from start to end (building the scene, phases and graphs included); the two "
        "parts are also timed apart. Rendering uses the recorded model as robosuite does (its visual "
        "meshes, 4x multisampling) on the CPU's software renderer (llvmpipe): its cost is the meshes' "
        "faces, not the pixels.\n"
        f"- SE3Retarget: {attempts} attempted trials (seeds (0, i)), delta OSC_POSE actions executed by the "
        "library's operational-space controller on the file's torque-driven arm, success = the sources' end "
        "configuration holding at the last state (and, beside it, reached at any step: MimicGen's rule, "
        "the same trials run again); no rendering. 'ours / bare physics' is the time of the "
        "trials over plain `mj_step` doing the same physics: every control step replayed from the state it "
        "started from with the torques the controller applied at each substep (the replay reproduces the "
        f"trials' joint positions to {worst_drift:.0e}).\n"
        "- re-render: mean |re-render - recorded frame| over every 5th recorded state, both cameras, grey "
        "levels 0-255, posed one physics step back as robosuite 1.5 renders. The floor plane's uniform "
        "texture is laid out differently by MuJoCo 4 than by the MuJoCo 3.3.7 that recorded the files, so "
        "it is also given without the floor's pixels.\n\n"
        + table(
            [
                "file",
                "counterfactual states / s",
                "validated / s",
                "rendered / s",
                f"rendered / s, {workers} processes",
                f"rendered / s, {workers} processes, no reflections",
                "SE3 trials / s",
                f"SE3 trials / s, {workers} processes",
                "SE3 successes",
                "ours / bare physics",
                "re-render diff",
                "failures",
            ],
            rows,
        )
        + f"\n\nTargets: >= 250 counterfactual states/s (30x the {ALPHA_STATES_PER_S} of the paper authors' "
        "alpha package, nearly all of it rendering two shadowed views through robosuite); >= 4.2 SE3 "
        f"trials/s (10x NVIDIA MimicGen's {MIMICGEN_TRIALS_PER_S:.2f} on robosuite 1.4.1 Stack, without "
        "cameras, at its 93 % success); physics ratio <= 2; re-render diff <= 1.\n\n"
        "Where the rendering time goes (Panda file, both 84x84 cameras, states/s, one core): each row leaves "
        "one part of robosuite's visual setup out; the last column is the mean difference from the full "
        "render (grey levels). The robot's and the pedestal's visual meshes (the faces counted above) "
        "are most of the cost, and the 1 % floor reflection draws them twice.\n\n"
        + table(["render", "states / s", "mean diff"], breakdown)
    )
    bar_chart(
        "external_speed",
        "robosuite-recorded Stack files: rocoda-torch against the alpha package and MimicGen",
        [
            ("counterfactual states / s", [*chart["cf"], ("alpha rocoda 0.1.1", ALPHA_STATES_PER_S)]),
            ("SE3 trials / s", [*chart["se3"], ("NVIDIA MimicGen", MIMICGEN_TRIALS_PER_S)]),
        ],
        ["/s", "/s"],
        "Regenerate with python benchmarks/external_speed.py",
    )
    body += "\n\n![counterfactual states and SE3 trials per second](../images/external_speed.png)"
    report("external_speed", "Recorded robosuite files", body, results, args.quick)


if __name__ == "__main__":
    main()
