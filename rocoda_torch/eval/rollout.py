"""Closed-loop rollouts of a policy in the built-in task its data came from.

Success is scored as robomimic scores it: an episode succeeds if the task's success check holds at any
step within the horizon (the episode ends there). Beside it every subtask signal is reported (reached at
any step), and whether the gripper re-grasped (closed without the first grasp signal, reopened, and later
grasped): the paper's emergent behaviour. The `missed_grasp` variant makes each rollout's first grasp
attempt miss (`perturb.MissedGrasp`), so that re-grasping is asked for in every rollout; after the miss it
reports both whether the gripper was commanded open again and whether the fingers, measured from the
geometry (`sim.aperture`), shut narrower than the target and then opened wider than it: a command only just
past open moves a gripper only part of the way.

Initial scenes come from `(seed, rollout index)` on their own random stream, disjoint from the streams the
expert demos and the augmentations draw from, so rollouts never start from a training scene. Several
rollouts run in lockstep and the policy sees them as one batch.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..sim.aperture import FingerGap, extent_along
from ..sim.mjcf import TEXTURES
from ..sim.task_env import TaskEnv
from ..sim.tasks import make_task
from .ensemble import ACT_ENSEMBLE_K, TemporalEnsembler
from .perturb import MissedGrasp
from .policy import Policy

ROLLOUT_STREAM = 0x5E7  # the random stream of rollout initial scenes (expert demos use stream 0)
PERTURB_STREAM = 0x5E8  # the missed_grasp perturbation's draws
VARIANTS = ("in_distribution", "ood_texture", "ood_distractors", "missed_grasp")
PICK_PLACE_VARIANTS = ("ood_texture", "ood_distractors")


def variant_configs(task: str, task_config: dict, variant: str, count: int) -> list[dict]:
    """The task configuration of each of `count` rollouts under `variant`.

    `ood_texture`: the held-out textures, one after the other (the training data has none);
    `ood_distractors`: every distractor in play. Only pick_place has these knobs. `missed_grasp` keeps the
    training configuration (its perturbation acts during the rollout)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; variants are {list(VARIANTS)}")
    if variant == "missed_grasp":
        grasp_target(make_task(task, **task_config))  # raises where the task has no grasp to miss
    if variant not in PICK_PLACE_VARIANTS:
        return [dict(task_config)] * count
    if task != "pick_place":
        raise ValueError(f"variant {variant!r} exists for pick_place only, not for {task!r}")
    if variant == "ood_texture":
        names = sorted(TEXTURES)
        return [{**task_config, "texture": names[i % len(names)]} for i in range(count)]
    from ..sim.tasks.pick_place import MAX_DISTRACTORS

    return [{**task_config, "num_distractors": MAX_DISTRACTORS}] * count


def grasp_target(task) -> tuple[str, str, str]:
    """(arm, grasp signal, object) of the task's first subtask with a signal and a target object."""
    for sub in task.subtasks:
        if sub.signal and sub.target in task.objects:
            return sub.arm, sub.signal, sub.target
    raise ValueError(
        f"variant 'missed_grasp' needs a subtask grasping an object; task {task.name!r} has none"
    )


@dataclass
class RolloutResults:
    """Per-rollout outcomes; `summary()` has the rates."""

    success: list[bool] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    signals: dict[str, list[bool]] = field(default_factory=dict)
    regrasp: list[bool] = field(default_factory=list)
    # missed_grasp: the first grasp was made to miss; after that, the gripper commanded open again; the
    # fingers shut narrower than the target, then opened wider than it across the line they close along;
    # after the reopening command, the object grasped (the grasp signal on).
    perturbed: list[bool] = field(default_factory=list)
    reopened_after_miss: list[bool] = field(default_factory=list)
    opened_after_miss: list[bool] = field(default_factory=list)
    grasped_after_miss: list[bool] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)  # the first rollout's frames, first camera
    env_steps: int = 0
    seconds: float = 0.0
    # How actions were executed: {"temporal_ensemble": True, "ensemble_k": k} or
    # {"temporal_ensemble": False, "query_every": n} (a chunk executed open loop, a new one every n steps).
    execution: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        n = len(self.success)
        out: dict[str, Any] = {
            "rollouts": n,
            "success_rate": float(np.mean(self.success)) if n else math.nan,
            "signal_rates": {k: float(np.mean(v)) for k, v in self.signals.items()},
            "regrasp_rate": float(np.mean(self.regrasp)) if n else math.nan,
            "mean_steps": float(np.mean(self.steps)) if n else math.nan,
            "rollout_steps_per_s": self.env_steps / self.seconds if self.seconds else math.nan,
        }
        if self.execution:
            out["execution"] = dict(self.execution)
        if self.perturbed:
            out["perturbed_rate"] = float(np.mean(self.perturbed))
            hit = [i for i, p in enumerate(self.perturbed) if p]
            for key, values in (
                ("reopened", self.reopened_after_miss),
                ("opened", self.opened_after_miss),
                ("regrasp", self.grasped_after_miss),
            ):
                rate = float(np.mean([values[i] for i in hit])) if hit else math.nan
                out[f"{key}_rate_when_perturbed"] = rate
        return out


class _GraspWatch:
    """Per rollout: has the gripper closed without the grasp signal, reopened, and grasped later?"""

    def __init__(self) -> None:
        self.closed = False
        self.missed = False  # a closed period ended without the grasp signal
        self.grasped_in_period = False
        self.regrasped = False

    def update(self, command: float, grasp_on: bool) -> None:
        closing = command > 0
        if closing:
            self.grasped_in_period |= grasp_on
            if grasp_on and self.missed:
                self.regrasped = True
        elif self.closed:  # reopened
            if not self.grasped_in_period:
                self.missed = True
            self.grasped_in_period = False
        self.closed = closing


def run_rollouts(
    policy: Policy,
    *,
    task: str,
    task_config: dict,
    action_kind: str,
    image_size: Sequence[int],
    eval_image: Callable[[str, torch.Tensor], torch.Tensor] | None = None,
    num_rollouts: int = 50,
    seed: int = 0,
    variant: str = "in_distribution",
    horizon: int | None = None,
    batch: int = 10,
    temporal_ensemble: bool = True,
    ensemble_k: float = ACT_ENSEMBLE_K,
    query_every: int | None = None,
    record_frames: bool = True,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
    on_step: Callable[[int, int, TaskEnv], None] | None = None,
) -> RolloutResults:
    """`num_rollouts` closed-loop episodes of `policy`, `batch` at a time. Without temporal ensembling the
    policy is queried every `query_every` steps (default: its chunk) and its chunk executed open loop.
    `eval_image(camera, images)` maps rendered (B, 3, H, W) frames as the training data's sample
    transforms would on average (see `CameraTransform.eval_image`). `on_step(rollout, t, env)` is called
    after each step of each running episode, to measure what the rates do not say (it must not change the
    scene)."""
    import time

    query_every = check_execution(policy.chunk, temporal_ensemble, ensemble_k, query_every)
    configs = variant_configs(task, task_config, variant, num_rollouts)
    out = RolloutResults(
        execution={"temporal_ensemble": True, "ensemble_k": float(ensemble_k)}
        if temporal_ensemble
        else {"temporal_ensemble": False, "query_every": query_every}
    )
    start = time.perf_counter()
    policy.eval()
    envs_by_config: dict[str, TaskEnv] = {}
    for first in range(0, num_rollouts, batch):
        idx = list(range(first, min(first + batch, num_rollouts)))
        envs = []
        for i in idx:
            key = repr(sorted(configs[i].items()))
            # One env per rollout of the batch; envs of one configuration are reused across batches.
            envs.append(_env_for(envs_by_config, key, len(envs), task, configs[i], action_kind))
        _run_batch(
            policy,
            envs,
            idx,
            seed=seed,
            image_size=tuple(image_size),
            eval_image=eval_image,
            horizon=horizon or envs[0].task.horizon,
            temporal_ensemble=temporal_ensemble,
            ensemble_k=ensemble_k,
            query_every=query_every,
            record=record_frames and first == 0,
            device=torch.device(device),
            out=out,
            miss_grasp=variant == "missed_grasp",
            on_step=on_step,
        )
        if progress:
            progress(len(idx))
    out.seconds = time.perf_counter() - start
    for env in envs_by_config.values():
        env.scene.close()
    return out


def check_execution(chunk: int, temporal_ensemble: bool, ensemble_k: float, query_every: int | None) -> int:
    """How often the policy is queried (1 with temporal ensembling), or a ValueError naming the setting."""
    if temporal_ensemble:
        if not math.isfinite(ensemble_k):
            raise ValueError(f"ensemble_k must be a finite number, got {ensemble_k!r}")
        return 1
    every = chunk if query_every is None else query_every
    if isinstance(every, bool) or not isinstance(every, int) or not 1 <= every <= chunk:
        raise ValueError(
            f"query_every must be a whole number of steps from 1 to the policy's chunk ({chunk}), "
            f"got {query_every!r}"
        )
    return every


def _env_for(cache: dict, key: str, slot: int, task: str, config: dict, action_kind: str) -> TaskEnv:
    full = f"{key}#{slot}"
    if full not in cache:
        cache[full] = TaskEnv(make_task(task, **config), action_kind=action_kind)
    return cache[full]


def _run_batch(
    policy: Policy,
    envs: list[TaskEnv],
    indices: list[int],
    *,
    seed: int,
    image_size: tuple[int, int],
    eval_image,
    horizon: int,
    temporal_ensemble: bool,
    ensemble_k: float,
    query_every: int,
    record: bool,
    device: torch.device,
    out: RolloutResults,
    miss_grasp: bool = False,
    on_step: Callable[[int, int, TaskEnv], None] | None = None,
) -> None:
    n = len(envs)
    for env, i in zip(envs, indices, strict=True):
        env.reset(np.random.default_rng([seed, i, ROLLOUT_STREAM]))
    grasp_signal = next((s.signal for s in envs[0].task.subtasks if s.signal), None)
    gripper_col = envs[0].dims_per_arm - 1
    done = np.zeros(n, bool)
    success = np.zeros(n, bool)
    steps = np.full(n, horizon)
    reached: dict[str, np.ndarray] = {}
    watches = [_GraspWatch() for _ in envs]
    misses: list[MissedGrasp] = []
    if miss_grasp:
        arm, miss_signal, target = grasp_target(envs[0].task)
        miss_col = list(envs[0].arms).index(arm) * envs[0].dims_per_arm + envs[0].dims_per_arm - 1
        misses = [
            MissedGrasp(env, arm, target, np.random.default_rng([seed, i, PERTURB_STREAM]))
            for env, i in zip(envs, indices, strict=True)
        ]
        holding = np.zeros(n, bool)
        reopened, regrasped = np.zeros(n, bool), np.zeros(n, bool)
        gaps = [FingerGap(env.scene, arm) for env in envs]
        shut, opened = np.zeros(n, bool), np.zeros(n, bool)
    history: deque[dict] = deque(maxlen=policy.obs_horizon)
    ensembler = TemporalEnsembler(policy.chunk, ensemble_k) if temporal_ensemble else None
    plan: torch.Tensor | None = None
    for t in range(horizon):
        frame = _observe(policy, envs, image_size, eval_image, device)
        if record and not done[0] and policy.cameras:
            out.frames.append(frame["raw"])
        while len(history) < policy.obs_horizon:  # the first frame repeated, as the Dataset pads
            history.append(frame)
        history.append(frame)
        obs = _stack(list(history), policy)
        if ensembler is not None:
            actions = ensembler(policy.predict_chunk(obs).float())
        else:
            if t % query_every == 0:
                plan = policy.predict_chunk(obs).float()
            actions = plan[:, t % query_every]
        actions = actions.cpu().numpy().astype(np.float64)
        for j, env in enumerate(envs):
            if done[j]:
                continue
            if misses:
                misses[j].before_step(actions[j][miss_col], bool(holding[j]))
            env.step(actions[j])
            out.env_steps += 1
            if on_step is not None:
                on_step(indices[j], t, env)
            signals = env.signals()
            for k, on in signals.items():
                reached.setdefault(k, np.zeros(n, bool))[j] |= on
            watches[j].update(actions[j][gripper_col], bool(signals.get(grasp_signal, False)))
            if misses:
                holding[j] = bool(signals.get(miss_signal, False))
                if misses[j].moved:  # counted from the forced miss on, not before it
                    reopened[j] |= actions[j][miss_col] <= 0
                    regrasped[j] |= reopened[j] and holding[j]
                    if not opened[j]:
                        gap = gaps[j]
                        wider = gap.width() > extent_along(env.scene, target, gap.axis())
                        opened[j] = shut[j] and wider
                        shut[j] |= not wider
            if env.success():
                success[j] = done[j] = True
                steps[j] = t + 1
        if done.all():
            break
    out.success += success.tolist()
    out.steps += steps.tolist()
    for k, v in reached.items():
        out.signals.setdefault(k, []).extend(v.tolist())
    out.regrasp += [w.regrasped for w in watches]
    out.perturbed += [m.moved for m in misses]
    if misses:
        out.reopened_after_miss += reopened.tolist()
        out.opened_after_miss += opened.tolist()
        out.grasped_after_miss += regrasped.tolist()


def _observe(policy: Policy, envs: list[TaskEnv], image_size, eval_image, device) -> dict:
    obs_rows = [env.observe() for env in envs]
    frame: dict[str, Any] = {"obs": {}, "images": {}}
    for k in policy.obs_keys:
        frame["obs"][k] = torch.as_tensor(
            np.stack([o[k] for o in obs_rows]), dtype=torch.float32, device=device
        )
    h, w = image_size
    for c, cam in enumerate(policy.cameras):
        pixels = np.stack([env.render(cam, h, w) for env in envs])
        if c == 0:
            frame["raw"] = pixels[0]
        images = torch.from_numpy(pixels).permute(0, 3, 1, 2).float().div_(255.0)
        if eval_image is not None:
            images = eval_image(cam, images)
        frame["images"][cam] = images.to(device)
    return frame


def _stack(frames: list[dict], policy: Policy) -> dict:
    return {
        "obs": {k: torch.stack([f["obs"][k] for f in frames], 1) for k in policy.obs_keys},
        "images": {c: torch.stack([f["images"][c] for f in frames], 1) for c in policy.cameras},
    }


__all__ = [
    "PERTURB_STREAM",
    "ROLLOUT_STREAM",
    "VARIANTS",
    "RolloutResults",
    "grasp_target",
    "run_rollouts",
    "variant_configs",
]
