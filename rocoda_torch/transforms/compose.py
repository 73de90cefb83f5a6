"""`Compose`: one list of transforms of both stages; each declares its stage and runs where it belongs.

Episode-stage transforms (`stage = "episode"`: SE3Retarget, CausalResample in episode mode) map episodes to
new, simulator-validated episodes once, before training. Online transforms (`stage = "online"`:
CausalResample in online mode) draw a fresh counterfactual of the states of every item: the Dataset calls
`prepare(episodes, env=...)` and `warm_up()` once in its own process, `prepare` again in each worker, then
`sample(source, frames, seed=, epoch=, index=, through=)` per item. Sample-stage
transforms (`stage = "sample"`: ResizeCrop, ColorJitter, ProprioNoise, ...) map one rendered training
sample to another on every `__getitem__`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

STAGES = ("episode", "online", "sample")


def stage_of(transform: Any) -> str:
    stage = getattr(transform, "stage", "sample")
    if stage not in STAGES:
        raise ValueError(f"{type(transform).__name__}.stage must be one of {STAGES}, got {stage!r}")
    return stage


class Compose:
    def __init__(self, transforms: Sequence[Any]) -> None:
        self.transforms = list(transforms)
        for t in self.transforms:
            stage_of(t)

    def __iter__(self) -> Iterator[Any]:
        return iter(self.transforms)

    def __len__(self) -> int:
        return len(self.transforms)

    def of_stage(self, stage: str) -> list[Any]:
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        return [t for t in self.transforms if stage_of(t) == stage]

    def __repr__(self) -> str:
        inner = ",\n    ".join(repr(t) for t in self.transforms)
        return f"Compose([\n    {inner}\n])"
