"""`AugmentedDemoDataset`: the drop-in `torch.utils.data.Dataset` over validated, augmented demos.

At construction the episode-stage transforms (SE3Retarget, CausalResample in episode mode) run once, in
order, and their results are cached (see `cache.py`). Each `__getitem__(i)` then takes the window of sample
i, draws an online counterfactual of its frames if an online CausalResample is composed, renders the
requested cameras with this process's own MuJoCo scene (built lazily, so forked and spawned DataLoader
workers each get theirs), applies the sample-stage transforms and hands the item to the layout adapter.

Every random draw of an item comes from `(seed, epoch, index)`: the same item whatever `num_workers`,
worker order or sampler; `set_epoch(e)` works like `DistributedSampler.set_epoch`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset
from torchvision import tv_tensors

from ..episodes import EpisodeSet
from ..io.h5cache import open_readonly
from ..io.robomimic import read_robomimic
from ..progress import Progress
from ..sim.env import TaskEnv
from ..sim.tasks import task_from_env_args
from ..transforms.compose import Compose
from .cache import EpisodeCache, cache_key, fingerprint
from .layouts import make_layout
from .windows import WindowIndex

ITEM_STREAM = 0x17E  # random stream of per-item draws


class AugmentedDemoDataset(Dataset):
    def __init__(
        self,
        source: str | os.PathLike | EpisodeSet,
        transforms: Compose | Sequence[Any] | None = None,
        *,
        cameras: Sequence[str] | None = None,
        image_size: int | tuple[int, int] = 84,
        obs_keys: Sequence[str] | None = None,
        state_keys: Sequence[str] | None = None,
        obs_horizon: int = 1,
        action_horizon: int = 1,
        layout: str = "canonical",
        layout_kwargs: dict[str, Any] | None = None,
        seed: int = 0,
        cache_dir: str | os.PathLike | None = None,
        num_build_workers: int = 0,
        frame_cache: bool = False,
        progress: bool = True,
    ) -> None:
        self.transforms = transforms if isinstance(transforms, Compose) else Compose(list(transforms or []))
        self._pid: int | None = None  # the process that owns the simulator below
        self._env: TaskEnv | None = None
        self._online_ready = False
        self.seed = int(seed)
        self.epoch = 0
        source_set = read_robomimic(source) if not isinstance(source, EpisodeSet) else source
        self.episodes, self.build_report = self._build(source_set, cache_dir, num_build_workers, progress)
        meta = self.episodes.meta
        self.meta = meta
        self.cameras = tuple(meta.cameras if cameras is None else cameras)
        self.image_size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        self.obs_keys = tuple(obs_keys) if obs_keys is not None else _low_dim_keys(self.episodes)
        self._check_keys()
        self.index = WindowIndex([len(e) for e in self.episodes], obs_horizon, action_horizon)
        self.online = self.transforms.of_stage("online")
        self.sample_transforms = self.transforms.of_stage("sample")
        # The proprio "state" that layouts concatenate (LeRobot's observation.state, ACT's qpos): the
        # observation keys but the objects' poses, unless chosen; the canonical layout keeps every key.
        self.state_keys = tuple(state_keys) if state_keys is not None else self._state_keys()
        self.layout = make_layout(
            layout,
            cameras=self.cameras,
            state_keys=None if layout == "canonical" else self.state_keys,
            **(layout_kwargs or {}),
        )
        self.stats = compute_stats(self.episodes, self.obs_keys)
        self.frames_path = self._build_frame_cache(cache_dir, progress) if frame_cache else None

    # ---- construction --------------------------------------------------------------------------------
    def _build(
        self, source: EpisodeSet, cache_dir, num_workers: int, progress: bool
    ) -> tuple[EpisodeSet, list[dict[str, Any]]]:
        stages = self.transforms.of_stage("episode")
        key = cache_key(fingerprint(source), [t.config() for t in stages], self.seed)
        cache = EpisodeCache(cache_dir, key)
        self.cache = cache
        if not stages:
            return source, []
        current, reports = source, []
        for i, t in enumerate(stages):
            cached = cache.load_stage(i)
            if cached is not None:
                current = cached
                reports.append(cache.stage_report(i))
                continue
            bar = Progress(f"{type(t).__name__} (stage {i + 1}/{len(stages)})", progress)
            out, report = t.generate(current, seed=self.seed, num_workers=num_workers, progress=bar.update)
            bar.close()
            if getattr(t, "keeps_sources", False):
                out = EpisodeSet([*current, *out], current.meta)
            out = out.without_frames()  # the cache keeps states: frames are rendered per item
            summary = {"transform": type(t).__name__, "episodes": len(out), "report": _report_dict(report)}
            current = cache.save_stage(i, out, summary)
            reports.append(summary)
        cache.finish({"key": key, "stages": reports, "episodes": len(current)})
        return current, reports

    def _build_frame_cache(self, cache_dir, progress: bool):
        """Render every frame of every episode for the chosen cameras once, into an HDF5 file next to the
        episode cache, for users who prefer disk to CPU. Frames of online counterfactuals differ for every
        item, so the two do not combine."""
        if self.transforms.of_stage("online"):
            raise ValueError(
                "frame_cache cannot be combined with an online CausalResample: "
                "its frames are new for every item"
            )
        h, w = self.image_size
        path = self.cache.dir / f"frames_{'-'.join(self.cameras)}_{h}x{w}.hdf5"
        if path.exists():
            return path
        import h5py

        self.cache.dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
        env = self._scene_env()
        bar = Progress("rendering the frame cache", progress)
        try:
            with h5py.File(tmp, "w") as f:
                sets = {
                    cam: f.create_dataset(
                        f"frames/{cam}", (len(self.index), h, w, 3), np.uint8, chunks=(1, h, w, 3)
                    )
                    for cam in self.cameras
                }
                row = 0
                for ep in self.episodes:
                    for state in np.asarray(ep.states):
                        env.scene.set_pose_state(state)
                        for cam, ds in sets.items():
                            ds[row] = env.scene.render(cam, h, w)
                        row += 1
                        bar.update(1)
            os.replace(tmp, path)
        finally:
            bar.close()
            if tmp.exists():
                tmp.unlink()
        return path

    def _check_keys(self) -> None:
        first = self.episodes[0]
        missing = [k for k in self.obs_keys if k not in first.obs]
        if missing:
            raise KeyError(f"obs keys {missing} are not in the episodes; they have {sorted(first.obs)}")
        unknown = [c for c in self.cameras if c not in self._scene_cameras()]
        if unknown:
            raise KeyError(f"cameras {unknown} are not in the scene; it has {list(self._scene_cameras())}")

    def _scene_cameras(self) -> tuple[str, ...]:
        return self._scene_env().scene.cameras

    def _state_keys(self) -> tuple[str, ...]:
        return tuple(k for k in self.obs_keys if k != "object")

    # ---- per-process simulator -------------------------------------------------------------------------
    def _scene_env(self) -> TaskEnv:
        """This process's TaskEnv (a DataLoader worker builds its own on first use)."""
        if self._env is None or self._pid != os.getpid():
            self._env = TaskEnv(
                task_from_env_args(self.meta.env_args), action_kind=self.meta.action_space.kind
            )
            self._pid = os.getpid()
            self._online_ready = False
        return self._env

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_env"] = None  # MuJoCo models and GL contexts stay in their process
        state["_pid"] = None
        state["_online_ready"] = False
        return state

    # ---- items ---------------------------------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def generator(self, index: int) -> torch.Generator:
        seed = np.random.SeedSequence([self.seed, self.epoch, int(index), ITEM_STREAM]).generate_state(1)[0]
        return torch.Generator().manual_seed(int(seed))

    def __getitem__(self, index: int) -> Any:
        return self.layout(self.canonical_item(index))

    def canonical_item(self, index: int) -> dict[str, Any]:
        """The item before the layout adapter (sample-stage transforms applied)."""
        w = self.index.window(int(index))
        ep = self.episodes[w.episode]
        env = self._scene_env()
        states = self._states(ep, w.obs_frames, index)
        item: dict[str, Any] = {
            "images": {cam: self._images(env, states, cam, w) for cam in self.cameras},
            "obs": self._obs(ep, w.obs_frames, states, env),
            "actions": torch.as_tensor(np.asarray(ep.actions)[w.action_steps], dtype=torch.float32),
            "obs_is_pad": torch.as_tensor(w.obs_is_pad),
            "action_is_pad": torch.as_tensor(w.action_is_pad),
            "index": int(index),
            "episode": ep.name,
            "episode_index": w.episode,
            "t": w.t,
        }
        if self.sample_transforms:  # their draws come from (seed, epoch, index)
            item["generator"] = self.generator(index)
        for t in self.sample_transforms:
            item = t(item)
        return item

    def _states(self, ep, frames: np.ndarray, index: int) -> np.ndarray:
        if not self.online:
            return np.asarray(ep.states)[frames]
        if not self._online_ready:
            for t in self.online:
                t.prepare(self.episodes, env=self._scene_env())
            self._online_ready = True
        states = np.asarray(ep.states)[frames]
        for t in self.online:
            states = t.sample(ep.name, frames, seed=self.seed, epoch=self.epoch, index=int(index))
        return states

    def _images(self, env: TaskEnv, states: np.ndarray, camera: str, window) -> tv_tensors.Image:
        if self.frames_path is not None:
            rows = int(self.index.starts[window.episode]) + window.obs_frames
            unique, inverse = np.unique(rows, return_inverse=True)  # h5py reads increasing, distinct rows
            frames = open_readonly(str(self.frames_path))[f"frames/{camera}"][unique][inverse]
        else:
            h, w = self.image_size
            rendered = []
            for state in states:
                env.scene.set_pose_state(state)  # positions are all a render needs
                rendered.append(env.scene.render(camera, h, w))
            frames = np.stack(rendered)
        pixels = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)
        return tv_tensors.Image(pixels)

    def _obs(self, ep, frames: np.ndarray, states: np.ndarray, env: TaskEnv) -> dict[str, torch.Tensor]:
        out = {}
        for k in self.obs_keys:
            if k == "object" and self.online:  # the objects are where the counterfactual put them
                value = env.object_obs_of(states)
            else:
                value = np.asarray(ep.obs[k])[frames]
            out[k] = torch.as_tensor(value, dtype=torch.float32)
        return out


def _without_frames(episodes: EpisodeSet) -> EpisodeSet:
    """The cache keeps states, not images: camera frames are rendered when items are drawn."""
    import dataclasses

    light = [
        dataclasses.replace(
            e, obs={k: v for k, v in e.obs.items() if len(getattr(v, "shape", ())) < 3}, next_obs={}
        )
        for e in episodes
    ]
    return EpisodeSet(light, episodes.meta)


def _low_dim_keys(episodes: EpisodeSet) -> tuple[str, ...]:
    first = episodes[0]
    return tuple(k for k, v in first.obs.items() if len(getattr(v, "shape", ())) == 2)


def compute_stats(episodes: EpisodeSet, obs_keys: Sequence[str]) -> dict[str, dict[str, torch.Tensor]]:
    """Mean, std, min and max of the actions and of each low-dim observation key over every step."""
    stats = {}
    columns = {"actions": [np.asarray(e.actions) for e in episodes]}
    for k in obs_keys:
        columns[k] = [np.asarray(e.obs[k]) for e in episodes]
    for k, parts in columns.items():
        x = np.concatenate(parts).astype(np.float64)
        stats[k] = {
            "mean": torch.as_tensor(x.mean(axis=0), dtype=torch.float32),
            "std": torch.as_tensor(x.std(axis=0), dtype=torch.float32),
            "min": torch.as_tensor(x.min(axis=0), dtype=torch.float32),
            "max": torch.as_tensor(x.max(axis=0), dtype=torch.float32),
        }
    return stats


def _report_dict(report: Any) -> dict[str, Any]:
    """What a stage reported, as JSON-able numbers (SE3Retarget's GenerationReport, CausalResample's
    RejectionStats)."""
    if hasattr(report, "draws"):
        return {
            "draws": int(sum(report.draws.values())),
            "accepted": int(sum(report.accepted.values())),
            "kept_from_source": int(sum(report.kept.values())),
        }
    return dict(vars(report))
