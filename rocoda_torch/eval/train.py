"""`rocoda train`: a policy on an augmented Dataset, with checkpoints, a progress bar and resumption.

A run's folder holds `config.json` (what it is), `checkpoints/step_<n>.pt` (written atomically, the last
one is where a killed run resumes), `train_log.jsonl` (one line per logged step) and, at the end,
`summary.json`. Data order, dropout and the CVAE's noise are seeded from the config's seed (the Dataset's
draws from `data_seed` where one is given): a run resumed
after a kill continues exactly where the uninterrupted run would be (the torch RNG state is checkpointed;
the global RNG of the calling process is left as it was).

Checkpoints hold tensors, numbers and JSON strings only, and load with `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from ..datasets import AugmentedDemoDataset
from ..datasets.cache import default_root
from ..io.robomimic import write_robomimic
from .config import TrainConfig, build_pipeline
from .device import resolve_device
from .errors import CheckpointError, ConfigError
from .policy import Policy
from .registry import POLICIES

CHECKPOINT_FORMAT = "rocoda-policy/1"
SAMPLER_STREAM = 0x5A3
INIT_STREAM = 0x1A1
STEP_STREAM = 0x57E  # the policy's own draws in a training step (dropout, the CVAE's latent sample)
LOG_EVERY = 50


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def cache_root(cfg: TrainConfig) -> Path:
    return Path(cfg.cache_dir) if cfg.cache_dir else default_root()


def source_file(cfg: TrainConfig, progress: bool = True) -> Path:
    """The config's source demos: its file, or a built-in task's expert demos recorded once into the cache
    (keyed by task, variant, count and seed) and reused by every run that asks for the same ones."""
    src = cfg.source
    if "file" in src:
        path = Path(src["file"])
        if not path.is_file():
            raise ConfigError(f"{cfg.where}: source file {str(path)!r} does not exist")
        return path
    from ..progress import Progress
    from ..sim.record import collect_expert_demos

    spec = {
        "task": src["task"],
        "num_demos": int(src.get("num_demos", 10)),
        "seed": int(src.get("seed", 0)),
        "task_config": src.get("task_config", {}),
    }
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]
    path = cache_root(cfg) / "sources" / f"{spec['task']}_{spec['num_demos']}_{digest}.hdf5"
    if path.is_file():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    bar = Progress(f"{spec['task']}: expert demos", enabled=progress, total=spec["num_demos"])
    # No frames in the source: the Dataset renders every frame from the states.
    demos, _ = collect_expert_demos(
        spec["task"],
        spec["num_demos"],
        seed=spec["seed"],
        cameras=(),
        progress=bar.update,
        task_config=spec["task_config"],
    )
    bar.close()
    write_robomimic(demos, path)  # atomic: a temporary name renamed when complete
    return path


def default_obs_keys(dataset_meta, cameras) -> list[str]:
    """Proprio of every arm (end-effector pose, gripper), plus the object poses for a low-dim policy."""
    keys = []
    for arm in dataset_meta.action_space.arms:
        keys += [f"{arm}_eef_pos", f"{arm}_eef_quat", f"{arm}_gripper_qpos"]
    if not cameras:
        keys.append("object")
    return keys


def build_dataset(cfg: TrainConfig, *, progress: bool = True) -> AugmentedDemoDataset:
    from ..io.robomimic import read_robomimic

    path = source_file(cfg, progress)
    policy_cfg = cfg.policy
    chunk = int(policy_cfg.get("chunk", 20))
    obs_keys = cfg.obs_keys
    if obs_keys is None:
        obs_keys = default_obs_keys(read_robomimic(path).meta, cfg.cameras)
    return AugmentedDemoDataset(
        path,
        build_pipeline(cfg),
        cameras=cfg.cameras,
        image_size=cfg.image_size,
        obs_keys=obs_keys,
        obs_horizon=int(policy_cfg.get("obs_horizon", 1)),
        action_horizon=chunk,
        seed=cfg.seed if cfg.data_seed is None else cfg.data_seed,
        cache_dir=cache_root(cfg),
        num_build_workers=cfg.num_build_workers,
        frame_cache=cfg.frame_cache and bool(cfg.cameras),
        progress=progress,
    )


def build_policy(cfg: TrainConfig, dataset: AugmentedDemoDataset) -> Policy:
    options = {k: v for k, v in cfg.policy.items() if k != "name"}
    cls = POLICIES[cfg.policy["name"]]
    dims = {k: int(dataset.stats[k]["mean"].numel()) for k in dataset.obs_keys}
    stats = dataset.stats
    for name in ("object_offsets", "object_frames"):  # derived tokens: pairs and stats from the data
        wanted = options.get(name)
        if wanted is True:
            from .offsets import RESOLVE, derived_stats

            options[name] = RESOLVE[name](dataset, cfg.where)
            stats = {**stats, **derived_stats(dataset.episodes, name, options[name])}
        elif wanted in (False, None):
            options.pop(name, None)
        else:
            raise ConfigError(f"{cfg.where}: policy option {name} must be true or false, got {wanted!r}")
    try:
        policy = cls(
            obs_keys=list(dataset.obs_keys),
            obs_dims=dims,
            action_dim=int(dataset.stats["actions"]["mean"].numel()),
            cameras=list(dataset.cameras),
            image_size=list(dataset.image_size),
            **options,
        )
    except TypeError as exc:
        raise ConfigError(f"{cfg.where}: policy {cfg.policy['name']!r}: {exc}") from None
    policy.fit_stats(stats)
    return policy


def data_info(cfg: TrainConfig, dataset: AugmentedDemoDataset) -> dict[str, Any]:
    """What a rollout needs to know about the data, stored in the checkpoint."""
    kwargs = dataset.meta.env_args.get("env_kwargs", {})
    return {
        "task": kwargs.get("task"),
        "task_config": kwargs.get("task_config", {}),
        "action_kind": dataset.meta.action_space.kind,
        "cameras": list(dataset.cameras),
        "image_size": list(dataset.image_size),
        "obs_keys": list(dataset.obs_keys),
        "episodes": len(dataset.episodes),
        "samples": len(dataset),
        "build_report": dataset.build_report,
    }


def _same_config(path: Path, cfg: TrainConfig) -> bool:
    """Whether a run folder's config.json is `cfg`, keys added since it was written taking their defaults
    (a run started before a key existed resumes)."""
    try:
        stored = TrainConfig.from_dict(json.loads(path.read_text()), where=str(path))
    except (ConfigError, ValueError):
        return False
    return stored.with_leads(0).to_dict() == cfg.to_dict()


def trained_config(ckpt: Mapping[str, Any], where: str = "<checkpoint>") -> TrainConfig:
    """The config a checkpoint was trained on, as the library would build its data now: a checkpoint
    written before counterfactual leads existed drew its counterfactuals without one."""
    return TrainConfig.from_dict(ckpt["train_config"], where=where).with_leads(0)


def checkpoints(run_dir: Path) -> list[Path]:
    return sorted((run_dir / "checkpoints").glob("step_*.pt"))


def save_checkpoint(path: Path, payload: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    torch.save(dict(payload), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """A checkpoint's contents (tensors, numbers, strings; nothing is unpickled) with its JSON decoded."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # a truncated or foreign file
        raise CheckpointError(f"{path}: not a rocoda policy checkpoint ({type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: not a rocoda policy checkpoint (expected format {CHECKPOINT_FORMAT!r})"
        )
    for key in ("policy_config", "train_config", "data"):
        ckpt[key] = json.loads(ckpt[key])
    return ckpt


def policy_from_checkpoint(ckpt: Mapping[str, Any], device: str | torch.device = "cpu") -> Policy:
    cls = POLICIES[ckpt["policy"]]
    policy = cls(**ckpt["policy_config"])
    policy.load_state_dict(ckpt["model"])
    return policy.to(device).eval()


class _Sampler(torch.utils.data.Sampler):
    """Epoch `epoch`'s permutation of the dataset from (seed, epoch), starting at batch `skip`."""

    def __init__(self, n: int, seed: int, epoch: int, skip_items: int) -> None:
        g = torch.Generator().manual_seed(_seed(seed, epoch, SAMPLER_STREAM))
        self.order = torch.randperm(n, generator=g)[skip_items:].tolist()

    def __iter__(self):
        return iter(self.order)

    def __len__(self) -> int:
        return len(self.order)


def train(
    cfg: TrainConfig,
    out_dir: str | os.PathLike,
    *,
    progress: bool = True,
    device: str | None = None,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Train `cfg` into `out_dir`, resuming from its last checkpoint; returns the run's summary.
    `stop_after` ends the call after that many steps of this call (for tests of resumption)."""
    # Before any work: a GPU that is not there should not wait for the dataset to be built.
    device = resolve_device(device or cfg.device, "--device" if device else f"{cfg.where}: 'device'")
    run = Path(out_dir)
    if run.exists() and not run.is_dir():
        raise ConfigError(f"--out {str(run)!r} is an existing file, not a run folder")
    run.mkdir(parents=True, exist_ok=True)
    config_path = run / "config.json"
    cfg = cfg.with_leads()  # what the data are made with, written out (a later default cannot change it)
    mine = json.dumps(cfg.to_dict(), indent=2, sort_keys=True)
    if config_path.exists() and not _same_config(config_path, cfg):
        raise ConfigError(f"{run}: holds a run of a different config (its config.json); choose another --out")
    if not config_path.exists():
        tmp = config_path.with_name(f".config.json.partial-{os.getpid()}")
        tmp.write_text(mine)
        os.replace(tmp, config_path)
    dataset = build_dataset(cfg, progress=progress)
    info = data_info(cfg, dataset)
    # The caller's RNG state is restored afterwards (CPU, and the GPU trained on).
    gpus = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=gpus):
        torch.manual_seed(_seed(cfg.seed, INIT_STREAM))
        policy = build_policy(cfg, dataset).to(device)
        optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        step = 0
        previous = checkpoints(run)
        if previous:
            ckpt = load_checkpoint(previous[-1], map_location=device)
            policy.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            torch.set_rng_state(ckpt["rng_state"])
            step = int(ckpt["step"])
        summary = _loop(cfg, run, dataset, policy, optimizer, info, step, device, progress, stop_after)
    return summary


def _loop(cfg, run, dataset, policy, optimizer, info, step, device, progress, stop_after) -> dict[str, Any]:
    per_epoch = len(dataset) // cfg.batch_size
    if per_epoch == 0:
        raise ConfigError(
            f"{cfg.where}: batch_size {cfg.batch_size} exceeds the dataset's {len(dataset)} samples"
        )
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="train", leave=False, dynamic_ncols=True)
    log = (run / "train_log.jsonl").open("a")
    started, first_step, done_here = time.perf_counter(), step, 0
    losses: list[float] = []
    policy.train()
    while step < cfg.steps and (stop_after is None or done_here < stop_after):
        epoch, offset = divmod(step, per_epoch)
        dataset.set_epoch(epoch)
        loader = DataLoader(
            dataset,
            batch_size=cfg.batch_size,
            sampler=_Sampler(len(dataset), cfg.seed, epoch, offset * cfg.batch_size),
            drop_last=True,
            num_workers=cfg.num_workers,
            generator=torch.Generator().manual_seed(_seed(cfg.seed, epoch)),
        )
        for batch in loader:
            batch = _to(batch, device)
            for group in optimizer.param_groups:  # a function of the step alone: resumes exactly
                group["lr"] = learning_rate(cfg, step)
            # Dropout and the latent sample draw from torch's RNG: it is set from (seed, step) before each
            # step, so that a run resumed in another process draws what the uninterrupted one would.
            torch.manual_seed(_seed(cfg.seed, STEP_STREAM, step))
            loss, logs = policy.compute_loss(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            optimizer.step()
            step += 1
            done_here += 1
            losses.append(logs["loss"])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{logs['loss']:.4f}", l1=f"{logs['l1']:.4f}")
            if step % LOG_EVERY == 0 or step == cfg.steps:
                log.write(json.dumps({"step": step, **logs, "seconds": time.perf_counter() - started}) + "\n")
                log.flush()
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                _save(run, cfg, policy, optimizer, info, step)
            if step >= cfg.steps or (stop_after is not None and done_here >= stop_after):
                break
    log.close()
    if bar is not None:
        bar.close()
    stored = run / "summary.json"
    if done_here == 0 and step >= cfg.steps and stored.exists():
        # A finished run entered again (its command rerun): nothing was trained here, its summary stands.
        return json.loads(stored.read_text())
    seconds = time.perf_counter() - started
    if not losses:  # finished before this call, killed before its summary: the log's last loss
        logged = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines() if line]
        losses = [logged[-1]["loss"]] if logged else []
    summary = {
        "steps": step,
        "train_steps_per_s": (step - first_step) / seconds if seconds and step > first_step else float("nan"),
        "final_loss": float(np.mean(losses[-LOG_EVERY:])) if losses else float("nan"),
        "first_losses": losses[:5],
        "checkpoint": str(checkpoints(run)[-1]) if checkpoints(run) else None,
        "data": {k: info[k] for k in ("task", "episodes", "samples")},
        "parameters": sum(p.numel() for p in policy.parameters()),
    }
    if step >= cfg.steps:
        tmp = run / f".summary.json.partial-{os.getpid()}"
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, stored)
    return summary


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The learning rate of step `step` (0-based) under the config's schedule."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    warm = max(1, cfg.warmup_steps)
    if step < warm:
        return cfg.lr * (step + 1) / warm
    progress = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def _save(run: Path, cfg: TrainConfig, policy: Policy, optimizer, info, step: int) -> None:
    save_checkpoint(
        run / "checkpoints" / f"step_{step:07d}.pt",
        {
            "format": CHECKPOINT_FORMAT,
            "policy": cfg.policy["name"],
            "policy_config": json.dumps(policy.config()),
            "train_config": json.dumps(cfg.to_dict()),
            "data": json.dumps(info, default=float),
            "model": policy.state_dict(),
            "optimizer": optimizer.state_dict(),
            "step": step,
            "rng_state": torch.get_rng_state(),
        },
    )


def _to(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.as_subclass(torch.Tensor).to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    return batch


__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "build_dataset",
    "build_policy",
    "load_checkpoint",
    "policy_from_checkpoint",
    "source_file",
    "train",
]
