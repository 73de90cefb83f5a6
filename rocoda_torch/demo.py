"""`rocoda demo`: the main job on a built-in task, end to end.

Expert source demos -> SE3Retarget to many new demos -> CausalResample counterfactuals -> an
AugmentedDemoDataset with online counterfactuals and visual/proprio augmentation -> a preview grid of
original and augmented frames and a summary table.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from .datasets import AugmentedDemoDataset
from .episodes import EpisodeSet
from .io.robomimic import write_robomimic
from .pictures import label
from .progress import Progress
from .sim.record import collect_expert_demos
from .sim.tasks import DEFAULT_TASK, make_task
from .transforms import CausalResample, ColorJitter, ProprioNoise, ResizeCrop, SE3Retarget


def run_demo(
    task: str = DEFAULT_TASK,
    out: str | os.PathLike = "rocoda_demo_out",
    num_demos: int = 10,
    seed: int = 0,
    quiet: bool = False,
    image_size: int = 84,
    num_generated: int = 200,
    num_workers: int = 2,
) -> dict[str, Path]:
    """Run the pipeline on `task` into `out`, print a summary; returns the paths written. `quiet`
    silences the progress bars."""
    make_task(task)  # an unknown task name fails here, before anything is written
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    timings = {}

    start = time.perf_counter()
    bar = Progress(f"{task}: expert demos", enabled=not quiet, total=num_demos)
    demos, attempts = collect_expert_demos(
        task, num_demos, seed=seed, image_size=image_size, progress=bar.update
    )
    bar.close()
    timings["expert demos"] = time.perf_counter() - start
    source_path = out_dir / f"{task}_source.hdf5"
    write_robomimic(demos, source_path)

    start = time.perf_counter()
    transforms = [
        SE3Retarget(num_generated),
        CausalResample(num_per_episode=1),
        CausalResample(mode="online"),
        ResizeCrop(),
        ColorJitter.for_task(task),
        ProprioNoise(0.01),
    ]
    dataset = AugmentedDemoDataset(
        source_path,
        transforms,
        image_size=image_size,
        obs_horizon=2,
        action_horizon=10,
        seed=seed,
        cache_dir=out_dir / "cache",
        num_build_workers=num_workers,
        progress=not quiet,
    )
    timings["augmentation (SE3Retarget, CausalResample)"] = time.perf_counter() - start
    augmented_path = dataset.cache.stage_file(1)

    start = time.perf_counter()
    preview_path = out_dir / f"{task}_preview.png"
    save_preview(demos, dataset, preview_path, image_size=max(image_size, 128))
    timings["preview"] = time.perf_counter() - start

    reports = dataset.build_report
    se3 = reports[0]["report"]
    causal = reports[1]["report"]
    generated = sum(e.provenance.augmentation == "SE3Retarget" for e in dataset.episodes)
    counterfactual = sum(e.provenance.augmentation == "CausalResample" for e in dataset.episodes)
    item = dataset[0]
    se3_rate = 100 * se3["successes"] / se3["attempts"]
    rejected = f"{causal['draws'] - causal['accepted']} of {causal['draws']} donor draws"
    rows = [
        ("task", task),
        ("expert source demos", f"{num_demos} ({num_demos}/{attempts} attempts succeeded)"),
        ("SE3Retarget", f"{generated} demos from {se3['attempts']} attempts ({se3_rate:.0f}% success)"),
        ("CausalResample (episode mode)", f"{counterfactual} counterfactual episodes, {rejected} rejected"),
        ("dataset", f"{len(dataset.episodes)} episodes, {len(dataset):,} samples"),
        ("one sample", ", ".join(f"{k} {tuple(v.shape)}" for k, v in _flat_tensors(item).items())),
        *((f"time: {k}", f"{v:.1f} s") for k, v in timings.items()),
        ("source demos", str(source_path)),
        ("augmented episodes", str(augmented_path)),
        ("preview", str(preview_path)),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:  # the summary is printed even with quiet, which silences the progress bars
        print(f"{k:<{width}}  {v}", flush=True)
    return {"source": source_path, "augmented": augmented_path, "preview": preview_path}


def save_preview(demos: EpisodeSet, dataset: AugmentedDemoDataset, path: Path, image_size: int = 128) -> None:
    """Rows: a source demo; a retargeted demo; online counterfactuals of the retargeted demo's frames;
    the same after the sample-stage augmentations, as the model sees them. Six evenly spaced steps."""
    from PIL import Image

    camera = dataset.cameras[0]
    env = dataset._scene_env()
    rows = []
    source = demos[0]
    rows.append(("source demo", [np.asarray(source.obs[f"{camera}_image"][t]) for t in _steps(len(source))]))
    ep_index = next(i for i, e in enumerate(dataset.episodes) if e.provenance.augmentation == "SE3Retarget")
    ep = dataset.episodes[ep_index]
    steps = _steps(len(ep))
    rows.append(("SE3Retarget", [_render(env, ep.states[t], camera, image_size) for t in steps]))
    first = int(dataset.index.starts[ep_index])
    counterfactual, augmented = [], []
    for t in steps:
        i = first + int(t)
        counterfactual.append(_render(env, dataset.item_states(i)[-1], camera, image_size))
        item = dataset.canonical_item(i)
        frame = item["images"][camera][-1].permute(1, 2, 0).mul(255).round().clamp(0, 255).byte().numpy()
        augmented.append(np.asarray(Image.fromarray(frame).resize((image_size, image_size), Image.NEAREST)))
    rows.append(("+ CausalResample (online)", counterfactual))
    rows.append(("+ resize/crop, proprio noise", augmented))
    tiles = []
    for text, frames in rows:
        frames = [np.asarray(Image.fromarray(f).resize((image_size, image_size))) for f in frames]
        tiles.append(label(np.concatenate(frames, axis=1), text))
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}.png")
    Image.fromarray(np.concatenate(tiles, axis=0)).save(tmp)
    os.replace(tmp, path)


def _steps(length: int, count: int = 6) -> np.ndarray:
    return np.linspace(0, length - 1, count).round().astype(int)


def _render(env, state: np.ndarray, camera: str, size: int) -> np.ndarray:
    env.scene.set_state(state)
    return env.scene.render(camera, size, size)


def _flat_tensors(item, prefix: str = "") -> dict:
    out = {}
    for k, v in item.items():
        if isinstance(v, dict):
            out.update(_flat_tensors(v, f"{prefix}{k}/"))
        elif hasattr(v, "shape"):
            out[f"{prefix}{k}"] = v
    return out
