"""The causal graphs CausalResample infers from a file's demos, and where the demos' own graphs differ from
their union: per joint phase, how many demos resample other partitions than the union would and how many
of their partitions lose donors (demos whose own arm touched them).

    python scripts/causal_graph_report.py FILE [FILE ...]

Any file CausalResample reads (one that `rocoda demo` or a Dataset cache wrote, or a recorded robosuite
file with its model_file); nothing is drawn or written.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from collections import Counter

from _file_reports import report_files

from rocoda_torch.io import read_robomimic
from rocoda_torch.transforms import CausalResample


def report(path: str) -> str:
    episodes = read_robomimic(path)
    bound = CausalResample().prepare(episodes.without_frames()).bound
    graphs, sampler = bound.graphs, bound.sampler
    differ, cut = Counter(), Counter()
    for name in graphs.per_episode:
        for seg in sampler.segments[name]:
            own = graphs.resampleable([seg.phases], name)
            if set(own) != set(graphs.resampleable([seg.phases])):
                differ[seg.phases] += 1
            cut[seg.phases] += sum(
                len(sampler.donors_for(name, p, [seg.phases])) < len(sampler.donors(name)) for p in own
            )
    lines = [f"{path}: {len(graphs.per_episode)} comparable demos", graphs.describe()]
    for phases in sorted(k for k in set(differ) | set(cut) if differ[k] or cut[k]):
        lines.append(
            f"  joint phase {phases}: {differ[phases]} demo segments resample other partitions than "
            f"the union would; {cut[phases]} of their partitions have fewer donors"
        )
    if not any(differ.values()) and not any(cut.values()):
        lines.append("  every demo's own graphs resample what their union does")
    return "\n".join(lines)


def main() -> None:
    report_files(__doc__, report)


if __name__ == "__main__":
    main()
