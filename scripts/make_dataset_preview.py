"""The picture of docs/dataset.md: `rocoda demo`'s preview grid (source, SE3Retarget, online
CausalResample, sample-stage augmentation), made with fewer generated demos so it takes a minute."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import shutil
import tempfile
from pathlib import Path

from rocoda_torch.demo import run_demo

OUT = Path(__file__).resolve().parent.parent / "docs" / "images"


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        paths = run_demo("stack_three", tmp, num_demos=10, num_generated=40, quiet=True)
        shutil.copyfile(paths["preview"], OUT / "dataset_preview.png")
    print(OUT / "dataset_preview.png")


if __name__ == "__main__":
    main()
