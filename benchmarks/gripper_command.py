"""What a policy commands its gripper at the step where its own training episodes first open it: whether
it has learnt the release on the data it was trained on, apart from whether its rollouts reach that
state. A policy that holds the cube over its seat and never opens (placement_error.py) either never
learnt to open there or meets states unlike those it learnt on; this tells the two apart.

    python benchmarks/gripper_command.py CKPT [CKPT ...] [--episodes 60] [--page gripper_command] [--quick]

For each checkpoint its training items are rebuilt from its config (the cache serves them) without the
per-item transforms (proprio noise: the recorded states as they are), and at each episode's first
opening command (the first close-to-open change of the first arm's gripper command) the policy predicts
from the item there: its own chunk's first action, and the mean of what the chunks predicted at the 20
steps before (up to the chunk length) say for that step, as ACT's ensembling (k = 0.01) weighs them
nearly alike. A command above 0 closes. The first `--episodes` episodes of each origin (the transform
that made them) are read; nothing is stepped or written in the run folders.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the caller chose a backend

import argparse

import numpy as np
import torch
from _report import report, table
from _runs import run_label, shown

from rocoda_torch.eval.train import build_dataset, load_checkpoint, policy_from_checkpoint, trained_config


def commands_at_release(path: str, per_origin: int) -> dict[str, tuple[list[float], list[float]]]:
    """origin -> (own chunk's first gripper command, mean of the earlier chunks' commands for that step)
    at each read episode's first opening command."""
    ckpt = load_checkpoint(path)
    cfg = trained_config(ckpt, where=path)
    ds = build_dataset(cfg, progress=False)
    ds.sample_transforms = []  # the states as recorded: no proprio noise
    policy = policy_from_checkpoint(ckpt).eval()
    column = ds.episodes.meta.action_space.dims_per_arm - 1
    out: dict[str, tuple[list[float], list[float]]] = {}

    def chunk_at(i: int) -> torch.Tensor:
        item = ds[i]
        obs = {"obs": {k: v[None] for k, v in item["obs"].items()}, "images": {}}
        return policy.predict_chunk(obs)[0, :, column]

    for e, ep in enumerate(ds.episodes):
        own, ensembled = out.setdefault(ep.provenance.augmentation or "recorded", ([], []))
        closed = np.asarray(ep.actions)[:, column] > 0
        opens = np.flatnonzero(closed[:-1] & ~closed[1:])
        if len(own) >= per_origin or len(opens) == 0:
            continue
        t, first = int(opens[0]) + 1, int(ds.index.starts[e])
        with torch.no_grad():
            own.append(float(chunk_at(first + t)[0]))
            back = range(min(policy.chunk, t + 1))
            ensembled.append(float(np.mean([float(chunk_at(first + t - k)[k]) for k in back])))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--episodes", type=int, default=60, help="episodes read per origin")
    parser.add_argument("--page", default="gripper_command", help="docs/benchmarks/PAGE.md")
    parser.add_argument("--quick", action="store_true", help="5 episodes per origin")
    args = parser.parse_args()
    per_origin = 5 if args.quick else args.episodes
    rows, results = [], {}
    for path in args.checkpoints:
        name = run_label(path)
        key = name.split("-")[0].replace("/", "_")
        for origin, (own, ensembled) in commands_at_release(path, per_origin).items():
            if not own:
                continue
            own_a, ens_a = np.array(own), np.array(ensembled)
            rows.append(
                [
                    name,
                    origin,
                    len(own),
                    f"{np.median(own_a):+.2f}",
                    f"{100 * (own_a <= 0).mean():.0f}",
                    f"{np.median(ens_a):+.2f}",
                    f"{100 * (ens_a <= 0).mean():.0f}",
                ]
            )
            results[f"opens_at_release_{key}_{origin}"] = float((own_a <= 0).mean())
    header = [
        "run",
        "episodes from",
        "episodes",
        "own chunk's first command (median)",
        "of them opening %",
        "earlier chunks' mean for that step (median)",
        "of them opening %",
    ]
    body = (
        f"At each training episode's first opening command (the first {per_origin} episodes of each "
        "origin), the policy's gripper command from the recorded state there (above 0 closes; the "
        "demos command +1 or -1): its own chunk's first action, and the mean of what the chunks of the "
        "steps before predicted for that step. The checkpoints:\n\n"
        + "".join(f"- `{shown(p)}`\n" for p in args.checkpoints)
        + "\n"
        + table(header, rows)
    )
    report(
        "gripper_command",
        "The gripper command at the training episodes' release",
        body,
        results,
        args.quick,
        page=args.page,
    )


if __name__ == "__main__":
    main()
