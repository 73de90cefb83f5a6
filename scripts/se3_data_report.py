"""What an SE3Retarget output holds, to compare generation seeds side by side: episode lengths, where each
subtask's target object starts (mean, spread and range of its x, y), the step each subtask's signal first
fires, and how the episodes share out over the source demos.

    python scripts/se3_data_report.py FILE [FILE ...]

FILE is any file SE3Retarget wrote (a Dataset cache's `stage_0.hdf5`, `rocoda augment`'s output); the
episodes' provenance names their segments and sources. Nothing is written.
"""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
from _file_reports import report_files

from rocoda_torch.io import read_robomimic


def _spread(values: np.ndarray, digits: int = 3) -> str:
    """mean ± std, from min to max, of a list of numbers (1-D) or of vectors (one row each)."""

    def fmt(x):
        r = np.round(x, digits)
        return f"{float(r):g}" if np.ndim(r) == 0 else str(r.tolist())

    return f"{fmt(values.mean(0))} ± {fmt(values.std(0))}, from {fmt(values.min(0))} to {fmt(values.max(0))}"


def report(path: str) -> str:
    episodes = read_robomimic(path)
    generated = [ep for ep in episodes if ep.provenance.augmentation == "SE3Retarget"]
    if not generated:
        return f"{path}: no episode says SE3Retarget made it (provenance): nothing to report"
    lengths = np.array([len(ep) for ep in generated], dtype=float)
    sources = Counter(ep.provenance.source_demo for ep in generated)
    starts: dict[tuple[str, str], list[np.ndarray]] = defaultdict(list)
    fired: dict[str, list[int]] = defaultdict(list)
    for ep in generated:
        for seg in ep.provenance.params.get("segments", []):
            target = seg.get("target")
            if seg["start"] == 0 and target and ep.datagen and target in ep.datagen.object_poses:
                starts[(seg["arm"], target)].append(ep.object_pose(target)[0, :2, 3])
        for signal, values in (ep.datagen.subtask_term_signals if ep.datagen else {}).items():
            on = np.flatnonzero(np.asarray(values) > 0)
            if len(on):
                fired[signal].append(int(on[0]))
    seeds = sorted({ep.provenance.seed for ep in generated}, key=str)
    top, top_n = sources.most_common(1)[0]
    lines = [
        f"{path}: {len(generated)} SE3Retarget episodes (seed {', '.join(map(str, seeds))}), "
        f"{len(sources)} source demos",
        f"  steps: {_spread(lengths, 1)}",
        f"  most used source: {top} ({top_n / len(generated):.0%}); least used: "
        f"{min(sources.values()) / len(generated):.0%}",
    ]
    for (arm, target), xy in sorted(starts.items()):
        lines.append(f"  {arm}'s first target {target}, start x, y (m): {_spread(np.array(xy))}")
    for signal, steps in sorted(fired.items()):
        arr = np.array(steps, dtype=float)
        lines.append(f"  signal {signal} first fires at step {_spread(arr, 1)} ({len(steps)} episodes)")
    return "\n".join(lines)


def main() -> None:
    report_files(__doc__, report)


if __name__ == "__main__":
    main()
