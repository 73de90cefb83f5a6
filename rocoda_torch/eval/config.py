"""The training configuration: a plain JSON (or TOML) file naming the source, the augmentation pipeline,
the policy and its sizes, the training schedule and the seed.

```json
{
  "source": {"task": "pick_place", "num_demos": 10, "seed": 0},
  "pipeline": [{"name": "SE3Retarget", "num_demos": 200}, {"name": "ResizeCrop"}],
  "cameras": ["agentview"], "image_size": 64,
  "policy": {"name": "act", "chunk": 20, "d_model": 128},
  "steps": 6000, "batch_size": 32, "seed": 0
}
```

`seed` seeds the initial weights, the batch order, dropout and the CVAE's noise, and (unless `data_seed`
is given) what the Dataset draws: SE3Retarget's demos, counterfactuals, per-item augmentation.

`source` is a built-in task's expert demos (`task`, `num_demos`, `seed`, optional `task_config`) or a file
(`{"file": "demos.hdf5"}`, relative to the config's folder). Each pipeline entry is a transform of
`rocoda_torch.transforms` by class name with its keyword arguments; `ColorJitter` takes `"for_task": true`
to switch itself off where colour is causal. `cameras: []` trains a low-dim policy.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .. import transforms as T
from .device import parse_device
from .errors import ConfigError

TRANSFORMS = {
    name: getattr(T, name)
    for name in (
        "SE3Retarget",
        "CausalResample",
        "ResizeCrop",
        "ColorJitter",
        "ProprioNoise",
        "ChannelPermutation",
        "GaussianBlur",
    )
}


@dataclass
class TrainConfig:
    source: dict[str, Any]
    pipeline: list[dict[str, Any]] = field(default_factory=list)
    cameras: list[str] = field(default_factory=lambda: ["agentview"])
    image_size: int = 64
    obs_keys: list[str] | None = None
    policy: dict[str, Any] = field(default_factory=lambda: {"name": "act"})
    steps: int = 6000
    batch_size: int = 32
    lr: float = 3e-4
    # "cosine": linear warm-up over `warmup_steps`, then cosine decay to zero at `steps`; "constant".
    lr_schedule: str = "cosine"
    warmup_steps: int = 200
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    num_workers: int = 1
    num_build_workers: int = 1
    # Render every frame once into the Dataset's frame cache instead of in the DataLoader workers at every
    # step (the same frames; not with an online CausalResample, whose frames are new for every item).
    frame_cache: bool = False
    seed: int = 0
    # The seed of what the Dataset draws (SE3Retarget's demos, counterfactuals, per-item augmentation);
    # None: `seed`. Fixing it trains several seeds (initial weights, batch order, dropout) on the same data.
    data_seed: int | None = None
    checkpoint_every: int = 1000
    device: str = "cpu"
    cache_dir: str | None = None
    where: str = field(default="<config>", repr=False)  # the file it was read from, for messages

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out.pop("where")
        if out["data_seed"] in (None, self.seed):  # the default: configs written before the key stay equal
            out.pop("data_seed")
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "<config>") -> TrainConfig:
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: a config is a mapping of keys, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)} - {"where"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r}; the keys are {sorted(known)}")
        if "source" not in data:
            raise ConfigError(f"{where}: missing key 'source' (a built-in task or a file)")
        cfg = cls(**data, where=where)
        cfg.check()
        return cfg

    def check(self) -> None:
        w = self.where
        src = self.source
        if not isinstance(src, dict) or (("task" in src) == ("file" in src)):
            raise ConfigError(f"{w}: 'source' must name either a built-in 'task' or a 'file', got {src!r}")
        if "task" in src:
            from ..sim.tasks import TASKS

            if src["task"] not in TASKS:
                raise ConfigError(f"{w}: source task {src['task']!r} is not a built-in task {sorted(TASKS)}")
            extra = sorted(set(src) - {"task", "num_demos", "seed", "task_config"})
            if extra:
                raise ConfigError(f"{w}: source has unknown key {extra[0]!r}")
        for key in ("steps", "batch_size", "image_size", "checkpoint_every"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{w}: {key!r} must be a positive integer, got {value!r}")
        if not isinstance(self.frame_cache, bool):
            raise ConfigError(f"{w}: 'frame_cache' must be true or false, got {self.frame_cache!r}")
        if self.frame_cache and any(isinstance(e, dict) and e.get("mode") == "online" for e in self.pipeline):
            raise ConfigError(
                f"{w}: 'frame_cache' cannot serve an online CausalResample (its frames are new for every "
                f"item): set it to false"
            )
        for key in ("seed", "data_seed"):
            value = getattr(self, key)
            if not (isinstance(value, int) and not isinstance(value, bool)) and not (
                key == "data_seed" and value is None
            ):
                raise ConfigError(f"{w}: {key!r} must be an integer, got {value!r}")
        for key in ("num_workers", "num_build_workers"):
            value = getattr(self, key)
            if not isinstance(value, int) or value < 0:
                raise ConfigError(f"{w}: {key!r} must be an integer >= 0, got {value!r}")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0):
            raise ConfigError(f"{w}: 'lr' must be a positive number, got {self.lr!r}")
        if self.lr_schedule not in ("cosine", "constant"):
            raise ConfigError(f"{w}: 'lr_schedule' must be 'cosine' or 'constant', got {self.lr_schedule!r}")
        if not isinstance(self.cameras, list) or not all(isinstance(c, str) for c in self.cameras):
            raise ConfigError(f"{w}: 'cameras' must be a list of camera names, got {self.cameras!r}")
        for i, entry in enumerate(self.pipeline):
            if not isinstance(entry, dict) or entry.get("name") not in TRANSFORMS:
                raise ConfigError(
                    f"{w}: pipeline[{i}] must be {{'name': <one of {sorted(TRANSFORMS)}>, ...}}, "
                    f"got {entry!r}"
                )
        parse_device(self.device, f"{w}: 'device'")
        from .registry import POLICIES

        if not isinstance(self.policy, dict) or self.policy.get("name") not in POLICIES:
            raise ConfigError(f"{w}: 'policy' must name one of {sorted(POLICIES)}, got {self.policy!r}")

    def with_leads(self, unset: int | None = None) -> TrainConfig:
        """This config with every episode-mode CausalResample's `lead` written out, so that what it
        trains on does not hang on a default: `unset` where none is given (None: the policy's chunk less
        one, what a Dataset draws with). A config stored before leads existed (a run folder's, a
        checkpoint's) is read with `unset=0`: its counterfactuals were drawn without one."""
        lead = max(0, int(self.policy.get("chunk", 20)) - 1) if unset is None else unset
        pipeline = []
        for entry in self.pipeline:
            entry = dict(entry)
            if entry.get("name") == "CausalResample" and entry.get("mode", "episode") == "episode":
                entry.setdefault("lead", lead)
            pipeline.append(entry)
        return dataclasses.replace(self, pipeline=pipeline)

    def task_name(self) -> str | None:
        return self.source.get("task")


def load_config(path: str | os.PathLike) -> TrainConfig:
    """Read a JSON or TOML config; relative `source.file` paths are taken from the config's folder."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except (ValueError, TypeError) as exc:  # json.JSONDecodeError and tomllib.TOMLDecodeError
        kind = "TOML" if path.suffix == ".toml" else "JSON"
        raise ConfigError(f"{path}: not a valid {kind} file: {exc}") from None
    if isinstance(data, dict) and isinstance(data.get("source"), dict) and "file" in data["source"]:
        file = Path(data["source"]["file"])
        data["source"]["file"] = str(file if file.is_absolute() else (path.parent / file).resolve())
    return TrainConfig.from_dict(data, where=str(path))


def build_transform(entry: dict[str, Any], task: str | None, where: str = "<config>") -> Any:
    kwargs = {k: v for k, v in entry.items() if k != "name"}
    cls = TRANSFORMS[entry["name"]]
    try:
        if cls is T.ColorJitter and kwargs.pop("for_task", False):
            if task is None:
                raise ConfigError(f"{where}: ColorJitter 'for_task' needs a built-in task source")
            return T.ColorJitter.for_task(task, **kwargs)
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: pipeline entry {entry['name']}: {exc}") from None


def build_pipeline(cfg: TrainConfig) -> list[Any]:
    return [build_transform(e, cfg.task_name(), cfg.where) for e in cfg.pipeline]


__all__ = ["TRANSFORMS", "ConfigError", "TrainConfig", "build_pipeline", "build_transform", "load_config"]
