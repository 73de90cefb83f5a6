"""What the action chunks of a checkpoint's training items show, by where each episode came from: how many
items' chunks are cut short (padded at a coherent segment's edge or the episode's end), and how many hold a
gripper command's change (a close to an open: a release; an open to a close: a grasp) within their
unpadded steps. A chunked policy learns the moment to open or close only from the items whose chunks
show the change; a counterfactual episode is cut wherever a resampled object changes its donor, and that
is where the phases change, at the gripper's events, unless the counterfactuals were drawn with a lead
(`CausalResample(lead=...)`). The last column says how many counterfactual items still show another
demo's state (what a lead costs).

    python benchmarks/chunk_coverage.py CKPT [CKPT ...] [--page chunk_coverage] [--quick]

Each checkpoint's data are rebuilt from its config (the cache serves them), with the Dataset's own windows
(its frame stack, chunk length and segment cuts); nothing is trained, stepped or written in the run
folders. `--quick`: the first 20 episodes of each origin.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the caller chose a backend

import argparse

import numpy as np
from _report import report, table
from _runs import run_label, shown

from rocoda_torch.eval.train import build_dataset, load_checkpoint, trained_config


def coverage(path: str, limit: int | None) -> tuple[dict[str, list[int]], int]:
    """(origin -> [items, padded, holding a release, holding a grasp, showing another demo's state],
    chunk length) of one checkpoint's training items, over the first `limit` episodes of each origin (all
    when None). An item shows another demo's state where its step's state differs from its source
    episode's (counterfactuals: an object or a finger opening taken from a donor)."""
    ckpt = load_checkpoint(path)
    cfg = trained_config(ckpt, where=path)
    ds = build_dataset(cfg, progress=False)
    episodes = list(ds.episodes)
    by_name = {e.name: e for e in episodes}
    changed: dict[int, np.ndarray] = {}
    dims = episodes[0].actions.shape[1] // len(ds.episodes.meta.arms)
    grippers = [(k + 1) * dims - 1 for k in range(len(ds.episodes.meta.arms))]
    counts: dict[str, list[int]] = {}
    seen: dict[str, set[int]] = {}
    for i in range(len(ds.index)):
        w = ds.index.window(i)
        ep = episodes[w.episode]
        origin = ep.provenance.augmentation or "recorded"
        taken = seen.setdefault(origin, set())
        if limit is not None and w.episode not in taken and len(taken) >= limit:
            continue
        taken.add(w.episode)
        closed = ep.actions[w.action_steps[~w.action_is_pad]][:, grippers] > 0
        c = counts.setdefault(origin, [0, 0, 0, 0, 0])
        c[0] += 1
        c[1] += bool(w.action_is_pad.any())
        c[2] += bool(np.any(closed[:-1] & ~closed[1:]))
        c[3] += bool(np.any(~closed[:-1] & closed[1:]))
        source = by_name.get(ep.provenance.source_demo or "")
        if w.episode not in changed:
            same = source is None or len(source) != len(ep)
            changed[w.episode] = (
                np.zeros(len(ep), dtype=bool)
                if same
                else np.any(np.abs(np.asarray(ep.states) - np.asarray(source.states)) > 1e-9, axis=1)
            )
        c[4] += bool(changed[w.episode][w.t])
    return counts, int(ds.index.action_horizon)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--page", default="chunk_coverage", help="docs/benchmarks/PAGE.md")
    parser.add_argument("--quick", action="store_true", help="the first 20 episodes of each origin")
    args = parser.parse_args()
    rows, results = [], {}
    for path in args.checkpoints:
        counts, chunk = coverage(path, 20 if args.quick else None)
        name = run_label(path)
        key = name.split("-")[0].replace("/", "_")
        for origin, (n, padded, opens, grasps, other) in counts.items():
            rows.append(
                [
                    name,
                    origin,
                    chunk,
                    n,
                    f"{100 * padded / n:.1f}",
                    f"{1000 * opens / n:.1f}",
                    f"{1000 * grasps / n:.1f}",
                    f"{100 * other / n:.1f}" if origin == "CausalResample" else "-",
                ]
            )
            results[f"release_chunks_per_1000_{key}_{origin}"] = 1000 * opens / n
    header = [
        "run",
        "episodes from",
        "chunk",
        "items",
        "chunk cut short %",
        "chunks holding a release, per 1,000 items",
        "holding a grasp, per 1,000",
        "showing another demo's state %",
    ]
    body = (
        "Every training item of each checkpoint's data, by the transform that made its episode "
        '("recorded": the source demos, or the generated ones where no transform is named). A chunk is '
        "cut short where it reaches its segment's or its episode's last step (the rest is padding, masked "
        "in the loss); a release or a grasp counts where the gripper command changes between two of its "
        "unpadded steps; a counterfactual item shows another demo's state where its step's state differs "
        "from its source episode's (an object or a finger opening taken from a donor). The checkpoints"
        + (" (the first 20 episodes of each origin)" if args.quick else "")
        + ":\n\n"
        + "".join(f"- `{shown(p)}`\n" for p in args.checkpoints)
        + "\n"
        + table(header, rows)
    )
    report(
        "chunk_coverage",
        "What the training items' action chunks show",
        body,
        results,
        args.quick,
        page=args.page,
    )


if __name__ == "__main__":
    main()
