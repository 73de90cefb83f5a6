"""`rocoda eval`: closed-loop rollouts of a checkpoint in the built-in task its data came from."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import UsageError
from .config import TrainConfig, build_transform
from .device import resolve_device
from .ensemble import ACT_ENSEMBLE_K
from .rollout import RolloutResults, check_execution, run_rollouts, variant_configs
from .train import CheckpointError, load_checkpoint, policy_from_checkpoint


def eval_image_fn(train_config: dict[str, Any]):
    """The evaluation view of the training pipeline's image transforms (`CameraTransform.eval_image`)."""
    from ..transforms.sample import CameraTransform

    cfg = TrainConfig.from_dict(train_config, where="<checkpoint>")
    task = cfg.task_name()
    camera_transforms = [
        t
        for t in (
            build_transform(e, task)
            for e in cfg.pipeline
            if e["name"] not in ("SE3Retarget", "CausalResample")
        )
        if isinstance(t, CameraTransform)
    ]

    def view(camera: str, images: torch.Tensor) -> torch.Tensor:
        for t in camera_transforms:
            images = t.eval_image(camera, images)
        return images

    return view


def checkpoint_rollouts(
    checkpoint: str | os.PathLike,
    *,
    rollouts: int = 50,
    seed: int = 0,
    variant: str = "in_distribution",
    batch: int = 10,
    horizon: int | None = None,
    device: str = "cpu",
    progress: bool = True,
    temporal_ensemble: bool = True,
    ensemble_k: float = ACT_ENSEMBLE_K,
    query_every: int | None = None,
    record_frames: bool = True,
    on_step=None,
) -> tuple[dict[str, Any], RolloutResults]:
    """The checkpoint (as `load_checkpoint` returns it) and `rollouts` episodes of its policy in the
    built-in task its data came from; nothing is written. How actions are executed (`temporal_ensemble`,
    `ensemble_k`, `query_every`) and `on_step` as `run_rollouts` takes them."""
    device = resolve_device(device, "--device")
    ckpt = load_checkpoint(checkpoint, map_location=device)
    info = ckpt["data"]
    if not info.get("task"):
        raise CheckpointError(
            f"{checkpoint}: its data came from no built-in task: there is no scene to roll out in"
        )
    try:
        variant_configs(info["task"], info["task_config"], variant, 1)
    except ValueError as exc:
        raise CheckpointError(f"{checkpoint}: {exc}") from None
    policy = policy_from_checkpoint(ckpt, device)
    try:
        check_execution(policy.chunk, temporal_ensemble, ensemble_k, query_every)
    except ValueError as exc:
        raise UsageError(f"{checkpoint}: {exc}") from None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=rollouts, desc=f"eval {variant}", leave=False)
    results = run_rollouts(
        policy,
        task=info["task"],
        task_config=info["task_config"],
        action_kind=info["action_kind"],
        image_size=info["image_size"],
        eval_image=eval_image_fn(ckpt["train_config"]),
        num_rollouts=rollouts,
        seed=seed,
        variant=variant,
        batch=batch,
        horizon=horizon,
        temporal_ensemble=temporal_ensemble,
        ensemble_k=ensemble_k,
        query_every=query_every,
        record_frames=record_frames,
        device=device,
        progress=bar.update if bar is not None else None,
        on_step=on_step,
    )
    if bar is not None:
        bar.close()
    return ckpt, results


def evaluate(
    checkpoint: str | os.PathLike,
    *,
    rollouts: int = 50,
    seed: int = 0,
    variant: str = "in_distribution",
    out_dir: str | os.PathLike | None = None,
    batch: int = 10,
    horizon: int | None = None,
    device: str = "cpu",
    progress: bool = True,
    temporal_ensemble: bool = True,
    ensemble_k: float = ACT_ENSEMBLE_K,
    query_every: int | None = None,
) -> dict[str, Any]:
    """Run `rollouts` episodes; write `eval_<variant>_seed<seed>.json`, a strip of the first rollout's
    frames (`.png`) and its GIF beside the checkpoint (or in `out_dir`); return the summary. Executed
    otherwise than ACT's default (ensembling with k = 0.01), the names end in `_k<K>` or `_every<N>` (the
    chunk executed open loop, a new one every N steps), so that the default evaluation is never replaced."""
    ckpt, results = checkpoint_rollouts(
        checkpoint,
        rollouts=rollouts,
        seed=seed,
        variant=variant,
        batch=batch,
        horizon=horizon,
        device=device,
        progress=progress,
        temporal_ensemble=temporal_ensemble,
        ensemble_k=ensemble_k,
        query_every=query_every,
    )
    summary = {
        "checkpoint": str(checkpoint),
        "step": int(ckpt["step"]),
        "task": ckpt["data"]["task"],
        "variant": variant,
        "seed": seed,
        "horizon": horizon,
        **results.summary(),
    }
    out = Path(out_dir) if out_dir is not None else Path(checkpoint).parent.parent
    out.mkdir(parents=True, exist_ok=True)
    stem = f"eval_{variant}_seed{seed}{execution_suffix(results.execution)}"
    _write_json(out / f"{stem}.json", summary)
    if results.frames:
        save_strip(results, out / f"{stem}.png")
        save_gif(results, out / f"{stem}.gif")
        summary["frames"] = str(out / f"{stem}.png")
    return summary


def execution_suffix(execution: dict[str, Any]) -> str:
    """'' for ACT's default execution, else what sets it apart, for file names."""
    if not execution["temporal_ensemble"]:
        return f"_every{execution['query_every']}"
    return "" if execution["ensemble_k"] == ACT_ENSEMBLE_K else f"_k{execution['ensemble_k']:g}"


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def save_strip(results: RolloutResults, path: Path, count: int = 8, scale: int = 2) -> None:
    from PIL import Image

    frames = results.frames
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    strip = np.concatenate([frames[i] for i in picks], axis=1)
    image = Image.fromarray(strip)
    image = image.resize((image.width * scale, image.height * scale), Image.NEAREST)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}.png")
    image.save(tmp)
    os.replace(tmp, path)


def save_gif(results: RolloutResults, path: Path, every: int = 4) -> None:
    from PIL import Image

    frames = [Image.fromarray(f) for f in results.frames[::every]]
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}.gif")
    frames[0].save(tmp, save_all=True, append_images=frames[1:], duration=every * 50, loop=0)
    os.replace(tmp, path)


__all__ = ["checkpoint_rollouts", "eval_image_fn", "evaluate", "save_gif", "save_strip"]
