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

import contextlib
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import mujoco
import numpy as np
import torch
from torch.utils.data import Dataset
from torchvision import tv_tensors

from ..backends import Backend, run_key
from ..causal.output import REACH_KEY, SEGMENT_KEY
from ..episodes import EpisodeSet, fingerprint
from ..io.h5cache import open_readonly, read_rows
from ..io.robomimic import read_robomimic
from ..progress import Progress
from ..sim.boundary import SimOptions, make_env, render_key
from ..sim.env import ControlledEnv
from ..sim.tasks import is_builtin
from ..transforms.compose import Compose
from .cache import EpisodeCache, cache_key
from .frame_cache import build_frame_cache, frame_cache_paths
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
        build_backend: Backend | None = None,
        frame_cache: bool = False,
        frames: str = "auto",
        recorded_frames_flipped: bool | None = None,
        sim: SimOptions | None = None,
        progress: bool = True,
    ) -> None:
        """`frames`: 'recorded' serves the file's own `obs/<camera>_image` frames (no simulator is built:
        files without a model work, real-robot ones too), 'render' renders every frame from its state,
        'auto' serves recorded frames when nothing changes states (no episode or online stage) and every
        camera was recorded, and renders otherwise. `recorded_frames_flipped`: whether the recorded frames
        are upside down (robosuite's raw frames are; robomimic's processed ones are upright); None detects
        it against a render where the file has a model, and takes them as upright where it has none.
        `sim`: how to build the simulator of a recorded dataset (asset roots, overrides of the arms and
        objects robosuite's naming would find)."""
        if frames not in ("auto", "recorded", "render"):
            raise ValueError(f"frames must be 'auto', 'recorded' or 'render', got {frames!r}")
        self.sim = sim
        self.transforms = transforms if isinstance(transforms, Compose) else Compose(list(transforms or []))
        self._pid: int | None = None  # the process that owns the simulator below
        self._env: ControlledEnv | None = None
        self._online_ready = False
        self._table_cache: _Table | None = None
        self._frames: np.ndarray | None = None  # this process's render buffer
        self.seed = int(seed)
        self._action_horizon = int(action_horizon)
        # In shared memory, so that `set_epoch` in the main process reaches persistent DataLoader workers
        # (each holds its own copy of the Dataset, made when it started).
        self._epoch = torch.zeros(1, dtype=torch.int64).share_memory_()
        if isinstance(source, EpisodeSet):
            source_set, where = source, "the source episodes"
        else:
            source_set, where = read_robomimic(source), f"source {os.fspath(source)!r}"
        if not len(source_set):
            raise ValueError(f"{where} holds no episodes")
        self.meta = source_set.meta
        self.where = where
        self.cameras = tuple(self.meta.cameras if cameras is None else cameras)
        self.image_size = _image_size(image_size)
        changes_states = bool(self.transforms.of_stage("episode") or self.transforms.of_stage("online"))
        self.frame_source = self._frame_source(frames, source_set, changes_states, frame_cache)
        self._flipped = recorded_frames_flipped
        # What can be checked on the source is checked before the (long) episode stages run.
        self._scene_source = source_set
        if self.frame_source == "render" or changes_states:
            self._check_cameras()
        if obs_keys is not None:
            self._check_obs_keys(source_set, tuple(obs_keys), where)
        self.episodes, self.build_report = self._build(
            source_set, cache_dir, num_build_workers, progress, build_backend
        )
        built = self.episodes.meta
        if (built.env_args, built.action_space.kind) != (self.meta.env_args, self.meta.action_space.kind):
            self._env = None  # a stage changed what the scene is built from (SE3Retarget's action_kind)
        self.meta = built
        self._scene_source = self.episodes.without_frames()
        if self.frame_source == "recorded" and self._flipped is None:
            self._flipped = self._detect_flip()
        self.online = self.transforms.of_stage("online")
        if self.online:
            # Bound here, in the main process, with their settle checks done once: workers start from them.
            for t in self.online:
                t.prepare(self.episodes, env=self._scene_env())
                self._warm_up(t, num_build_workers, build_backend)
            self._online_ready = True
        if obs_keys is not None:
            self.obs_keys = tuple(obs_keys)
        else:
            self.obs_keys = _low_dim_keys(self.episodes)
            if self.online:  # recorded keys the simulator cannot recompute would be stale in a new draw
                stale = set(self._scene_env().stale_obs_keys())
                self.obs_keys = tuple(k for k in self.obs_keys if k not in stale)
        self._check_obs_keys(self.episodes, self.obs_keys, f"the augmented episodes of {where}")
        self.index = WindowIndex(
            [len(e) for e in self.episodes],
            obs_horizon,
            action_horizon,
            [e.extras.get(SEGMENT_KEY) for e in self.episodes],
            [e.extras.get(REACH_KEY) for e in self.episodes],
        )
        self.sample_transforms = self.transforms.of_stage("sample")
        # The proprio "state" that layouts concatenate (LeRobot's observation.state, ACT's qpos): the
        # observation keys but the objects' poses, unless chosen; the canonical layout keeps every key.
        self.state_keys = tuple(state_keys) if state_keys is not None else self._state_keys()
        if unknown := [k for k in self.state_keys if k not in self.obs_keys]:
            raise KeyError(f"state_keys {unknown} are not among the obs keys {list(self.obs_keys)}")
        self.layout = make_layout(
            layout,
            cameras=self.cameras,
            state_keys=None if layout == "canonical" else self.state_keys,
            **(layout_kwargs or {}),
        )
        self.stats = compute_stats(self.episodes, self.obs_keys)
        self._table()  # made here, so that forked workers share it
        # camera -> its frame cache file, when frame_cache is on
        self.frame_paths = (
            self._build_frame_cache(progress, num_build_workers, build_backend) if frame_cache else None
        )

    # ---- construction --------------------------------------------------------------------------------
    def _build(
        self, source: EpisodeSet, cache_dir, num_workers: int, progress: bool, backend: Backend | None = None
    ) -> tuple[EpisodeSet, list[dict[str, Any]]]:
        stages = self.transforms.of_stage("episode")
        for t in stages:
            fit = getattr(t, "for_action_horizon", None)
            if fit is not None:  # counterfactual episodes drawn for this chunk length (CausalResample)
                fit(self._action_horizon)
        configs = [t.config() for t in stages]
        source_print = fingerprint(source)
        key = cache_key(source_print, configs, self.seed)
        cache = EpisodeCache(cache_dir, key)
        self.cache = cache
        self.build_log: dict[str, Any] = {"built_stages": [], "adopted_stages": [], "waited_s": 0.0}
        if not stages:
            return source, []
        with contextlib.ExitStack() as stack:
            if not cache.complete:  # a finished cache is read without the lock: its files never change
                self.build_log["waited_s"] = stack.enter_context(cache.build_lock(announce=progress))
            current, reports = source, []
            for i, t in enumerate(stages):
                # The pipeline that ends with this stage has the same episodes up to here (the same
                # source, configurations and seed): its cache and this one share them both ways.
                shorter = None
                if i < len(stages) - 1:
                    shorter = EpisodeCache(cache_dir, cache_key(source_print, configs[: i + 1], self.seed))
                cached = cache.load_stage(i)
                if cached is None and shorter is not None and cache.adopt_stage(i, shorter):
                    cached = cache.load_stage(i)
                    self.build_log["adopted_stages"].append(i)
                if cached is not None:
                    current = cached
                    reports.append(cache.stage_report(i))
                    continue
                bar = Progress(f"{type(t).__name__} (stage {i + 1}/{len(stages)})", progress)
                current, summary = self._run_stage(cache, i, t, current, num_workers, bar, backend)
                bar.close()
                reports.append(summary)
                self.build_log["built_stages"].append(i)
                if shorter is not None and not shorter.complete:
                    self._publish(shorter, cache, i, reports, len(current))
            if not cache.complete:
                cache.finish({"key": key, "stages": reports, "episodes": len(current)})
        return current, reports

    @staticmethod
    def _publish(shorter: EpisodeCache, cache: EpisodeCache, i: int, reports: list, episodes: int) -> None:
        """Stages 0..i into the cache of the pipeline that ends with stage i (a table's RoCoDA row before
        its MimicGen row), unless someone is building it right now (they will finish it themselves)."""
        with shorter.lock_if_free() as free:
            if free and not shorter.complete:
                if all(shorter.stage_exists(j) or shorter.adopt_stage(j, cache) for j in range(i + 1)):
                    shorter.finish({"key": shorter.key, "stages": reports[: i + 1], "episodes": episodes})

    def _warm_up(self, t, num_workers: int, backend: Backend | None) -> None:
        """An online transform's settle verdicts: those an earlier construction kept beside the episode
        cache, then the rest computed (`warm_up`) and kept for the next one."""
        if not hasattr(t, "settles_json"):
            t.warm_up()
            return
        name = f"settles_{run_key(t.config(), mujoco.__version__)}.json"
        text = self.cache.read_side_file(name)
        if text is not None:
            try:
                t.load_settles_json(text)
            except ValueError as exc:
                warnings.warn(f"{self.cache.dir / name}: {exc}; settling again", stacklevel=3)
        known = len(t._settles)
        t.warm_up(num_workers, backend)
        if len(t._settles) > known:
            self.cache.write_side_file(name, t.settles_json())

    def _run_stage(self, cache: EpisodeCache, i: int, t, current: EpisodeSet, num_workers: int, bar, backend):
        out, report = t.generate(
            current, seed=self.seed, num_workers=num_workers, progress=bar.update, backend=backend
        )
        if getattr(t, "keeps_sources", False):
            out = EpisodeSet([*current, *out], current.meta)
        out = out.without_frames()  # the cache keeps states: frames are rendered per item
        summary = {"transform": type(t).__name__, "episodes": len(out), "report": _report_dict(report)}
        return cache.save_stage(i, out, summary), summary

    def _build_frame_cache(
        self, progress: bool, num_workers: int, backend: Backend | None
    ) -> dict[str, Path]:
        """Every frame rendered once into files beside the episode cache (see `frame_cache.py`), by the
        build's workers, for users who prefer disk to CPU. Frames of online counterfactuals differ for
        every item, so the two do not combine."""
        if self.transforms.of_stage("online"):
            raise ValueError(
                "frame_cache cannot be combined with an online CausalResample: "
                "its frames are new for every item"
            )
        paths = frame_cache_paths(self.cache.dir, self.cameras, self.image_size, render_key(self.sim))
        missing = [cam for cam, path in paths.items() if not path.exists()]
        if not missing:
            return paths
        bar = Progress(f"rendering the frame cache ({', '.join(missing)})", progress)
        try:
            return build_frame_cache(
                self._scene_source,
                self.cache.dir,
                self.cameras,
                self.image_size,
                sim=self.sim,
                num_workers=num_workers,
                backend=backend,
                progress=bar.update,
            )
        finally:
            bar.close()

    @staticmethod
    def _check_obs_keys(episodes: EpisodeSet, keys: tuple[str, ...], where: str) -> None:
        """Every episode has every key, as one vector per step."""
        for e in episodes:
            missing = [k for k in keys if k not in e.obs]
            if missing:
                has = sorted(e.obs)
                raise KeyError(f"{where}: episode {e.name!r} has no obs keys {missing}; it has {has}")
            for k in keys:
                shape = tuple(getattr(e.obs[k], "shape", ()))
                if len(shape) != 2 or shape[0] != len(e):
                    raise ValueError(
                        f"{where}: episode {e.name!r} obs key {k!r} has shape {shape}; an obs key needs "
                        f"one vector per step, ({len(e)}, D) (camera frames are rendered: use cameras=)"
                    )

    def _check_cameras(self) -> None:
        unknown = [c for c in self.cameras if c not in self._scene_cameras()]
        if unknown:
            raise KeyError(f"cameras {unknown} are not in the scene; it has {list(self._scene_cameras())}")

    def _frame_source(self, frames: str, source: EpisodeSet, changes_states: bool, frame_cache: bool) -> str:
        """'recorded' or 'render' (see `frames` in __init__), with a clear error where it cannot be."""
        if frames == "render":
            return "render"
        missing = [(e.name, c) for e in source for c in self.cameras if f"{c}_image" not in e.obs]
        if frames == "auto":
            return "render" if changes_states or frame_cache or missing or not self.cameras else "recorded"
        if changes_states:
            raise ValueError(
                f"{self.where}: frames='recorded' cannot serve counterfactual or retargeted states: their "
                f"frames were never recorded (use frames='render' or 'auto')"
            )
        if missing:
            demo, cam = missing[0]
            raise KeyError(
                f"{self.where}: demo {demo!r} has no recorded frames obs/{cam}_image for camera {cam!r}; "
                f"it has {sorted(k for k in source[demo].obs if k.endswith('_image'))}"
            )
        return "recorded"

    def _detect_flip(self) -> bool:
        """Whether recorded frames are upside down, by comparing the first frame of each camera with a
        render of its state both ways up; upright (robomimic's convention) when there is no model."""
        ep = self.episodes[0]
        if "model_file" not in ep.attrs and not is_builtin(self.meta.env_args):
            return False
        env = self._scene_env()
        votes = []
        state = np.asarray(ep.states[0])
        env.set_render_state(state)
        for cam in self.cameras:
            recorded = np.asarray(ep.obs[f"{cam}_image"][0], dtype=np.float32)
            h, w = recorded.shape[:2]
            render = env.scene.render(cam, h, w).astype(np.float32)
            votes.append(np.abs(render[::-1] - recorded).mean() < np.abs(render - recorded).mean())
        return bool(np.mean(votes) > 0.5)

    def _scene_cameras(self) -> tuple[str, ...]:
        return self._scene_env().scene.cameras

    def _state_keys(self) -> tuple[str, ...]:
        return tuple(k for k in self.obs_keys if k != "object")

    # ---- per-process simulator -------------------------------------------------------------------------
    def _scene_env(self) -> ControlledEnv:
        """This process's simulator (a DataLoader worker builds its own on first use)."""
        if self._env is None or self._pid != os.getpid():
            self._env = make_env(self._scene_source, options=self.sim)
            self._pid = os.getpid()
            self._online_ready = False
        return self._env

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_env"] = None  # MuJoCo models and GL contexts stay in their process
        state["_pid"] = None
        state["_online_ready"] = False
        state["_table_cache"] = None  # a spawned worker makes its own rather than unpickling a copy
        state["_frames"] = None
        return state

    # ---- items ---------------------------------------------------------------------------------------
    @property
    def epoch(self) -> int:
        return int(self._epoch[0])

    def set_epoch(self, epoch: int) -> None:
        """Draw epoch `epoch`'s augmentations from now on, here and in every DataLoader worker of this
        Dataset, persistent ones included. Call it before iterating the epoch's loader."""
        self._epoch[0] = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def generator(self, index: int) -> torch.Generator:
        seed = np.random.SeedSequence([self.seed, self.epoch, int(index), ITEM_STREAM]).generate_state(1)[0]
        return torch.Generator().manual_seed(int(seed))

    def __getitem__(self, index: int) -> Any:
        return self.layout(self.canonical_item(index))

    def __getitems__(self, indices: Sequence[int]) -> list[Any]:
        """A batch's items, as `DataLoader` asks for them (with automatic batching): the same items as
        `__getitem__` one by one, made together, so that their frames are rendered back to back and the
        tensor work is a few whole-batch operations instead of many small ones between renders."""
        return [self.layout(item) for item in self.canonical_items(indices)]

    def canonical_item(self, index: int) -> dict[str, Any]:
        """The item before the layout adapter (sample-stage transforms applied)."""
        return self.canonical_items([index])[0]

    def canonical_items(self, indices: Sequence[int]) -> list[dict[str, Any]]:
        """The items `indices` before the layout adapter; each depends on its own index only."""
        indices = [int(i) for i in indices]
        if not indices:
            return []
        windows = [self.index.window(i) for i in indices]
        n, table, starts = len(indices), self._table(), self.index.starts
        obs_rows = np.concatenate([starts[w.episode] + w.obs_frames for w in windows])
        action_rows = torch.from_numpy(np.concatenate([starts[w.episode] + w.action_steps for w in windows]))
        states = np.concatenate([self._states(w, i) for w, i in zip(windows, indices, strict=True)])
        if self.frame_source == "recorded":
            env = None
            images = {cam: self._recorded(cam, windows).unflatten(0, (n, -1)) for cam in self.cameras}
        else:
            env = self._scene_env()
            images = {
                cam: self._images(env, states, cam, obs_rows).unflatten(0, (n, -1)) for cam in self.cameras
            }
        obs = {
            k: v.unflatten(0, (n, -1)).unbind() for k, v in self._obs(table, obs_rows, states, env).items()
        }
        actions = table.actions[action_rows].unflatten(0, (n, -1)).unbind()
        obs_is_pad = torch.from_numpy(np.stack([w.obs_is_pad for w in windows])).unbind()
        action_is_pad = torch.from_numpy(np.stack([w.action_is_pad for w in windows])).unbind()
        items = []
        for b, (index, w) in enumerate(zip(indices, windows, strict=True)):
            item: dict[str, Any] = {
                "images": {cam: tv_tensors.Image(x[b]) for cam, x in images.items()},
                "obs": {k: v[b] for k, v in obs.items()},
                "actions": actions[b],
                "obs_is_pad": obs_is_pad[b],
                "action_is_pad": action_is_pad[b],
                "index": index,
                "episode": self.episodes[w.episode].name,
                "episode_index": w.episode,
                "t": w.t,
            }
            if self.sample_transforms:  # their draws come from (seed, epoch, index)
                item["generator"] = self.generator(index)
            for t in self.sample_transforms:
                item = t(item)
            items.append(item)
        return items

    def item_states(self, index: int) -> np.ndarray:
        """The simulator states `[time, qpos, qvel]` that item `index`'s frames are rendered from: the
        window's own, or the online counterfactual of them drawn for this (seed, epoch, index)."""
        return self._states(self.index.window(int(index)), int(index))

    def _table(self) -> _Table:
        """Every episode's states, actions and obs keys, one after the other in the order of
        `index.starts`, made once per process so that a batch only gathers rows."""
        if self._table_cache is None:
            self._table_cache = _Table.of(self.episodes, self.obs_keys)
        return self._table_cache

    def _states(self, w, index: int) -> np.ndarray:
        if not self.online:
            return self._table().states[self.index.starts[w.episode] + w.obs_frames]
        if not self._online_ready:
            for t in self.online:
                t.prepare(self.episodes, env=self._scene_env())
            self._online_ready = True
        states = None
        for t in self.online:
            states = t.sample(
                self.episodes[w.episode].name,
                w.obs_frames,
                seed=self.seed,
                epoch=self.epoch,
                index=index,
                through=int(w.action_steps[-1]),
            )
        return states

    def _recorded(self, camera: str, windows) -> torch.Tensor:
        """(frames, 3, H, W) float32 in [0, 1]: the recorded frames of the windows, upright, resized to
        `image_size` where the file's differ."""
        parts = []
        for w in windows:
            source = self.episodes[w.episode].obs[f"{camera}_image"]
            unique, inverse = np.unique(w.obs_frames, return_inverse=True)  # h5py reads increasing rows
            parts.append(np.asarray(source[unique])[inverse])
        frames = np.concatenate(parts)
        if self._flipped:
            frames = frames[:, ::-1]
        chw = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)
        out = chw.to(torch.float32, memory_format=torch.contiguous_format).div_(255.0)
        if tuple(out.shape[-2:]) != self.image_size:
            out = torch.nn.functional.interpolate(out, size=self.image_size, mode="bilinear", antialias=True)
        return out

    def _images(self, env: ControlledEnv, states: np.ndarray, camera: str, rows: np.ndarray) -> torch.Tensor:
        """(frames, 3, H, W) float32 in [0, 1] of `camera` at `states` (rows of the frame cache, if on)."""
        if self.frame_paths is not None:
            frames = read_rows(open_readonly(str(self.frame_paths[camera]))[f"frames/{camera}"], rows)
        else:
            # Rendered into one reused buffer: the float copy below is the batch's only image allocation.
            frames = self._frame_buffer(len(states))
            for j, state in enumerate(states):
                env.set_render_state(state)  # positions are all a render needs
                env.scene.render(camera, *self.image_size, out=frames[j])
        chw = torch.from_numpy(frames).permute(0, 3, 1, 2)
        return chw.to(torch.float32, memory_format=torch.contiguous_format).div_(255.0)

    def _frame_buffer(self, frames: int) -> np.ndarray:
        h, w = self.image_size
        if self._frames is None or self._frames.shape[0] != frames:
            self._frames = np.empty((frames, h, w, 3), np.uint8)
        return self._frames

    def _obs(
        self, table: _Table, rows: np.ndarray, states: np.ndarray, env: ControlledEnv | None
    ) -> dict[str, torch.Tensor]:
        picked = torch.from_numpy(rows)
        # The objects are where an online counterfactual put them: their keys are recomputed.
        moved = env.object_observations_of(states) if self.online and env is not None else {}
        out = {}
        for k in self.obs_keys:
            if k in moved:
                out[k] = torch.as_tensor(moved[k], dtype=torch.float32)
            else:
                out[k] = table.obs[k][picked]  # a gather: a copy, which transforms may write into
        return out


class _Table(NamedTuple):
    states: np.ndarray  # (steps, state_dim) float64, as the simulator takes them
    actions: torch.Tensor  # (steps, action_dim) float32
    obs: dict[str, torch.Tensor]  # key -> (steps, D) float32

    @classmethod
    def of(cls, episodes: EpisodeSet, obs_keys: Sequence[str]) -> _Table:
        def column(parts) -> torch.Tensor:
            return torch.as_tensor(np.concatenate([np.asarray(x) for x in parts]), dtype=torch.float32)

        return cls(
            np.concatenate([np.asarray(e.states, dtype=np.float64) for e in episodes]),
            column(e.actions for e in episodes),
            {k: column(e.obs[k] for e in episodes) for k in obs_keys},
        )


def _image_size(size: int | Sequence[int]) -> tuple[int, int]:
    hw = (size, size) if isinstance(size, int) else tuple(int(v) for v in size)
    if len(hw) != 2 or min(hw) < 1:
        raise ValueError(f"image_size must be a positive int or (height, width), got {size!r}")
    return hw  # type: ignore[return-value]


def _low_dim_keys(episodes: EpisodeSet) -> tuple[str, ...]:
    """The one-vector-per-step keys that every episode has (a counterfactual of a recorded dataset lacks
    the keys that cannot be recomputed at its new states)."""
    keys = [k for k, v in episodes[0].obs.items() if len(getattr(v, "shape", ())) == 2]
    for e in episodes:
        keys = [k for k in keys if k in e.obs]
    return tuple(keys)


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
