"""Where a checkpoint's training data show the gripper narrower than its source's with an open command (the
lesson the paper's re-grasping rests on: a closed hand near the cube, told to open), beside where its
policy's hand is when a forced miss leaves it closed on air.

    python benchmarks/regrasp_coverage.py CKPT [CKPT ...] [--leads 19 0] [--rollouts 20] [--seed 1000]
        [--page regrasp_coverage] [--quick]

Each checkpoint's data are rebuilt from its config (the cache serves what was made before) once for every
`--leads` value, with each episode-mode CausalResample's lead set to it, so that the same row's
counterfactuals with and without a lead stand side by side (a checkpoint's own `finger_lead`, where its
config sets one, is kept, at most the lead, and named in the data column). A counterfactual step counts
where the source's gripper command is open (the actions are the source's) and the fingers' summed opening
is at least 5 mm narrower than the source's at that step (a finger opening taken from another demo or
drawn). For every such step the distance from the tool (the end-effector site) to the task's first grasp
target is read from the MuJoCo state, and the table gives, in bands of that distance, the share of the
open-command steps that show a narrowed hand. The rollouts are `rocoda eval --variant missed_grasp`'s: at
the control step the target slides away, the tool's distance to it, and whether the policy commands the
gripper open again after. Nothing in the run folders is written; the data's cache may gain the rebuilt
counterfactuals.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the caller chose a backend

import argparse
import dataclasses
import itertools

import numpy as np
from _plot import bar_chart
from _report import report, table
from _runs import checkpoint_arguments, gripper_column, per_checkpoint, run_label, shown

from rocoda_torch.eval.evaluate import checkpoint_rollouts
from rocoda_torch.eval.rollout import grasp_target
from rocoda_torch.eval.train import build_dataset, load_checkpoint, trained_config
from rocoda_torch.sim.aperture import FingerGap, extent_along
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task

NARROWER = 0.005  # m, summed over the fingers: an opening that is not the source's own
BANDS = (0.05, 0.10, 0.15, 0.25)  # m, tool to target; the last band is everything beyond
JUMP = 0.04  # m in one control step: the missed_grasp perturbation moved the target


def with_lead(cfg, lead: int):
    pipeline = [
        {**e, "lead": lead}
        if e.get("name") == "CausalResample" and e.get("mode", "episode") == "episode"
        else dict(e)
        for e in cfg.pipeline
    ]
    return dataclasses.replace(cfg, pipeline=pipeline)


def finger_lead_of(cfg, lead: int) -> int | None:
    """The finger lead the episode-mode CausalResample of `cfg` draws with at `lead`, None where it is
    the lead itself."""
    for e in cfg.pipeline:
        if e.get("name") == "CausalResample" and e.get("finger_lead") is not None:
            finger = min(int(e["finger_lead"]), lead)
            return None if finger == lead else finger
    return None


def data_label(lead: int, finger: int | None) -> str:
    return f"lead {lead}" + ("" if finger is None else f", finger lead {finger}")


def band_of(distance: float) -> int:
    return int(np.searchsorted(BANDS, distance))


def data_coverage(path: str, lead: int, limit: int | None) -> dict:
    """Per distance band: [open-command counterfactual steps, of those with a narrowed hand], and the
    narrowed steps' distances (m), over the first `limit` counterfactual episodes (all when None)."""
    ckpt = load_checkpoint(path)
    info = ckpt["data"]
    cfg = with_lead(trained_config(ckpt, where=path), lead)
    ds = build_dataset(cfg, progress=False)
    env = TaskEnv(make_task(info["task"], **info["task_config"]), action_kind=info["action_kind"])
    arm, _, target = grasp_target(env.task)
    col = gripper_column(env, arm)
    episodes = list(ds.episodes)
    by_name = {e.name: e for e in episodes}
    counts = np.zeros((len(BANDS) + 1, 2), dtype=np.int64)
    narrowed: list[float] = []
    seen = 0
    for ep in episodes:
        source = by_name.get(ep.provenance.source_demo or "")
        if ep.provenance.augmentation != "CausalResample" or source is None or len(source) != len(ep):
            continue
        if limit is not None and seen >= limit:
            break
        seen += 1
        for t in np.flatnonzero(ep.actions[:, col] <= 0):
            env.set_state(source.states[t])
            width_source = float(env.controllers[arm].finger_positions().sum())
            env.set_state(ep.states[t])
            width = float(env.controllers[arm].finger_positions().sum())
            tool = env.scene.eef_pose_matrix(arm)[:3, 3]
            d = float(np.linalg.norm(tool - env.scene.object_pose_matrix(target)[:3, 3]))
            b = band_of(d)
            counts[b, 0] += 1
            if width < width_source - NARROWER:
                counts[b, 1] += 1
                narrowed.append(d)
    env.scene.close()
    return {
        "counts": counts.tolist(),
        "narrowed": narrowed,
        "episodes": seen,
        "task": info["task"],
        "finger_lead": finger_lead_of(cfg, lead),
    }


class MissWatch:
    """Per rollout: the tool's distance to the target at the step the target slid (one value a rollout, or
    none), and what the hand does after: whether the fingers open again, how near the tool then comes to
    the target, and where it is when the fingers close again (read from the finger joints, not from the
    commands: a hand that opens is one the policy told to). Open and closed are against the target: the
    gap between the fingers (`sim.aperture`, from the geometry) wider or narrower than the target is across
    the line they close along."""

    def __init__(self, arm: str, target: str) -> None:
        self.arm, self.target = arm, target
        self.last: dict[int, np.ndarray] = {}
        self.at_miss: dict[int, float] = {}
        self.slid_from: dict[int, np.ndarray] = {}  # where the target was before it slid
        self.gaps: dict[int, FingerGap] = {}
        self.shut: set[int] = set()  # rollouts whose fingers closed on air after the miss
        self.opened: dict[int, bool] = {}
        self.widest: dict[int, float] = {}  # the widest gap after the hand closed on air
        self.clearance: dict[int, float] = {}  # that gap less the target's width then
        self.nearest: dict[int, float] = {}  # closest tool-to-target distance once the hand is open
        self.closed_again: dict[int, tuple[float, float]] = {}  # (to the target, to where it was)

    def __call__(self, rollout: int, t: int, env) -> None:
        p = env.scene.object_pose_matrix(self.target)[:3, 3].copy()
        tool = env.scene.eef_pose_matrix(self.arm)[:3, 3]
        before = self.last.get(rollout)
        self.last[rollout] = p
        if rollout not in self.at_miss:
            if before is not None and np.linalg.norm(p - before) > JUMP:
                self.at_miss[rollout] = float(np.linalg.norm(tool - p))
                self.slid_from[rollout] = before
            return
        if rollout in self.closed_again:
            return
        gap = self.gaps.get(rollout)
        if gap is None or gap.scene is not env.scene:
            gap = self.gaps[rollout] = FingerGap(env.scene, self.arm)
        width = gap.width()
        across = extent_along(env.scene, self.target, gap.axis())
        if rollout not in self.shut:  # the fingers first close on air
            if width < across:
                self.shut.add(rollout)
            return
        if width > self.widest.get(rollout, -np.inf):
            self.widest[rollout], self.clearance[rollout] = width, width - across
        if not self.opened.get(rollout):
            self.opened[rollout] = width > across
            return
        d = float(np.linalg.norm(tool - p))
        self.nearest[rollout] = min(d, self.nearest.get(rollout, np.inf))
        if width < across:
            self.closed_again[rollout] = (d, float(np.linalg.norm(tool - self.slid_from[rollout])))


def rollout_misses(path: str, rollouts: int, seed: int) -> dict:
    ckpt = load_checkpoint(path)
    arm, _, target = grasp_target(make_task(ckpt["data"]["task"], **ckpt["data"]["task_config"]))
    watch = MissWatch(arm, target)
    _, out = checkpoint_rollouts(
        path,
        rollouts=rollouts,
        seed=seed,
        variant="missed_grasp",
        progress=False,
        record_frames=False,
        on_step=watch,
    )
    n = len(out.perturbed)
    return {
        "distances": [watch.at_miss.get(i) for i in range(n)],
        "opened": [bool(watch.opened.get(i)) for i in range(n)],
        "widest": [watch.widest.get(i) for i in range(n)],
        "clearance": [watch.clearance.get(i) for i in range(n)],
        "nearest": [watch.nearest.get(i) for i in range(n)],
        "closed_again": [watch.closed_again.get(i) for i in range(n)],
        "perturbed": list(out.perturbed),
        "reopened": list(out.reopened_after_miss),
    }


def band_names() -> list[str]:
    edges = [0.0, *BANDS]
    names = [f"{lo * 100:.0f}-{hi * 100:.0f} cm" for lo, hi in itertools.pairwise(edges)]
    return [*names, f"over {BANDS[-1] * 100:.0f} cm"]


def share(narrowed: int, steps: int) -> str:
    return f"{100 * narrowed / steps:.1f} % ({narrowed}/{steps})" if steps else "- (0/0)"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoints", nargs="+", help="checkpoints of policies trained on counterfactuals")
    checkpoint_arguments(parser)
    parser.add_argument(
        "--leads", type=int, nargs="+", default=[19, 0], help="the CausalResample leads to rebuild with"
    )
    parser.add_argument("--page", default="regrasp_coverage", help="docs/benchmarks/PAGE.md")
    parser.add_argument(
        "--quick", action="store_true", help="20 counterfactual episodes and 3 rollouts a checkpoint"
    )
    args = parser.parse_args()
    if any(lead < 0 for lead in args.leads):
        raise SystemExit(f"--leads {args.leads}: a lead is a number of control steps, 0 or more")
    limit, rollouts = (20, 3) if args.quick else (None, args.rollouts)
    jobs = [(p, lead, limit) for p in args.checkpoints for lead in args.leads]
    covered = per_checkpoint(data_coverage, jobs, args.workers)
    misses = per_checkpoint(
        rollout_misses, [(p, rollouts, args.seed) for p in args.checkpoints], args.workers
    )
    header = [
        "run",
        "data",
        "counterfactual episodes",
        *band_names(),
        "narrowed steps' distance, cm: 10th pct / median",
    ]
    rows, results = [], {}
    for (path, lead, _), c in zip(jobs, covered, strict=True):
        name = run_label(path)
        cells = [share(n, s) for s, n in c["counts"]]
        near = np.asarray(c["narrowed"]) * 100
        spread = f"{np.percentile(near, 10):.1f} / {np.median(near):.1f}" if len(near) else "-"
        rows.append([name, data_label(lead, c["finger_lead"]), c["episodes"], *cells, spread])
        key = name.split("-")[0].replace("/", "_")
        s, n = np.asarray(c["counts"])[: BANDS.index(0.10) + 1].sum(axis=0)  # 0-5 and 5-10 cm
        finger = "" if c["finger_lead"] is None else f"_finger{c['finger_lead']}"
        results[f"narrowed_share_within_10cm_{key}_lead{lead}{finger}"] = n / s if s else float("nan")
    for path, m in zip(args.checkpoints, misses, strict=True):
        d = [x for x, p in zip(m["distances"], m["perturbed"], strict=True) if p and x is not None]
        hit = [i for i, p in enumerate(m["perturbed"]) if p]
        reopened = sum(m["reopened"][i] for i in hit)
        by_band = np.bincount([band_of(x) for x in d], minlength=len(BANDS) + 1)
        cells = [f"{k} at the miss" for k in by_band]
        spread = f"{np.percentile(np.asarray(d) * 100, 10):.1f} / {np.median(d) * 100:.1f}" if d else "-"
        rows.append(
            [run_label(path), f"rollouts: reopened after the miss {reopened}/{len(hit)}", "-", *cells, spread]
        )
        key = run_label(path).split("-")[0].replace("/", "_")
        results[f"reopened_after_miss_{key}"] = reopened / len(hit) if hit else float("nan")
        results[f"median_distance_at_miss_cm_{key}"] = float(np.median(d) * 100) if d else float("nan")
    after_rows = []
    for path, m in zip(args.checkpoints, misses, strict=True):
        hit = [i for i, p in enumerate(m["perturbed"]) if p]
        opened = [i for i in hit if m["opened"][i]]
        widest = np.array([m["widest"][i] for i in hit if m["widest"][i] is not None]) * 1000
        spare = np.array([m["clearance"][i] for i in hit if m["clearance"][i] is not None]) * 1000
        nearest = np.array([m["nearest"][i] for i in opened if m["nearest"][i] is not None]) * 100
        again = [m["closed_again"][i] for i in opened if m["closed_again"][i] is not None]
        to_cube = np.array([a for a, _ in again]) * 100
        to_old = np.array([b for _, b in again]) * 100
        med = lambda x: f"{np.median(x):.1f}" if len(x) else "-"
        after_rows.append(
            [
                run_label(path),
                f"{np.median(widest):.0f} / {widest.max():.0f}" if len(widest) else "-",
                f"{np.median(spare):+.0f}" if len(spare) else "-",
                f"{len(opened)}/{len(hit)}",
                f"{np.percentile(nearest, 10):.1f} / {med(nearest)}" if len(nearest) else "-",
                f"{len(again)}/{len(opened)}",
                f"{med(to_cube)} / {med(to_old)}",
            ]
        )
        key = run_label(path).split("-")[0].replace("/", "_")
        results[f"median_widest_after_miss_mm_{key}"] = (
            float(np.median(widest)) if len(widest) else float("nan")
        )
        results[f"median_clearance_after_miss_mm_{key}"] = (
            float(np.median(spare)) if len(spare) else float("nan")
        )
        results[f"fingers_open_after_miss_{key}"] = len(opened) / len(hit) if hit else float("nan")
        results[f"median_nearest_after_opening_cm_{key}"] = (
            float(np.median(nearest)) if len(nearest) else float("nan")
        )
        results[f"closed_again_{key}"] = len(again) / len(opened) if opened else float("nan")
    task = covered[0]["task"] if covered else "-"
    if not args.quick:  # a quick run must not replace the picture the docs show
        labels = [
            f"{run_label(p).split('-')[0]}, {data_label(lead, c['finger_lead'])}"
            for (p, lead, _), c in zip(jobs, covered, strict=True)
        ]
        groups = [
            (
                f"tool {band} from the target",
                [
                    (label, 100 * n / s if s else 0.0)
                    for label, c in zip(labels, covered, strict=True)
                    for s, n in [c["counts"][b]]
                ],
            )
            for b, band in enumerate(band_names())
        ]
        at_miss = [
            (
                run_label(p).split("-")[0],
                100 * np.mean([band_of(x) <= BANDS.index(0.15) for x in m["distances"] if x is not None]),
            )
            for p, m in zip(args.checkpoints, misses, strict=True)
        ]
        groups.append(("rollouts: the tool within 15 cm when the miss came", at_miss))
        bar_chart(
            args.page,
            f"{task}: open-command steps showing a hand narrower than its source's, by distance (%)",
            groups,
            "%",
            note="bars: the share of the counterfactual steps with an open gripper command in that band",
        )
    body = (
        f"Task `{task}`. Data rows: in each band of the tool's distance to the first grasp target, the share "
        "of the counterfactual steps with an open gripper command whose fingers are at least "
        f"{NARROWER * 1000:.0f} mm narrower (summed) than their source's at that step. Rollout rows "
        f"(`missed_grasp`, {rollouts} rollouts, seed {args.seed}): how many rollouts had the tool in each "
        "band when the target slid away, and how many commanded the gripper open at any later step. The "
        "checkpoints:\n\n"
        + "".join(f"- `{shown(p)}`\n" for p in args.checkpoints)
        + "\n"
        + table(header, rows)
        + "\n\nAfter the miss, from the geometry (`rocoda_torch.sim.aperture`: the gap between the finger "
        "pads, against the target's width along the line between them; the hand first closes on air, "
        "narrower than the target; an open command above counts at any step, a hand told to half-open "
        "with it): the widest gap after that (mm; fully open 92 mm, and the built-in Panda's pads stand "
        "12 mm apart at joint zero), that gap less the target's width then (mm, median), in how many "
        "rollouts the fingers open wider than the target again, how near the tool then comes to it (cm), "
        "and in how many the fingers close again (narrower than the target), with the tool's distance then "
        "to the target and to where the target was before it slid (cm, medians):\n\n"
        + table(
            [
                "run",
                "widest gap after, mm: median / most",
                "spare, mm",
                "open wider than the target again",
                "nearest to the target once open: 10th pct / median",
                "close again",
                "at the close: to the target / to where it was",
            ],
            after_rows,
        )
    )
    report(
        "regrasp_coverage",
        "Closed hands with an open command: where the data show them",
        body,
        results,
        args.quick,
        args.page,
    )


if __name__ == "__main__":
    main()
