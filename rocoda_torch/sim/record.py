"""Record episodes of a policy in a TaskEnv as `Episode`s with robomimic observations and datagen_info."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..episodes import DatagenInfo, Episode, EpisodeSet, Provenance
from .task_env import TaskEnv
from .tasks import make_task

SUCCESS_HOLD_STEPS = 5  # steps the success check must hold before an expert episode ends


@dataclass
class Attempt:
    """One expert attempt: the recorded episode and whether (and why not) it succeeded."""

    episode: Episode
    success: bool
    timed_out: dict[str, list[int]]


def episode_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """The generator for draw `index` of run `seed` (no global RNG anywhere)."""
    return np.random.default_rng([seed, index, stream])


def record_expert(
    env: TaskEnv,
    seed: int,
    index: int,
    *,
    cameras: Sequence[str] = (),
    image_size: int = 84,
    name: str | None = None,
) -> Attempt:
    """Reset to the initial state drawn by `(seed, index)` and run the task's expert to completion."""
    rng = episode_rng(seed, index)
    env.reset(rng)
    expert = env.task.make_expert(env, rng)
    held = 0
    rec = _Recorder(env, cameras, image_size)
    for _ in range(env.task.horizon):
        if expert.done:
            break
        action = expert.act(env)
        rec.before_step(action)
        env.step(action)
        rec.after_step()
        held = held + 1 if env.success() else 0
        if held >= SUCCESS_HOLD_STEPS:
            break
    success = env.success()
    ep = rec.finish(
        name or f"demo_{index}",
        Provenance(source_demo="", augmentation="expert", params={"task": env.task.name}, seed=seed),
    )
    ep.attrs["seed_index"] = index
    return Attempt(ep, success, expert.timed_out)


def replay_actions(env: TaskEnv, initial_state: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """States visited when `actions` are replayed from `initial_state` (row t: the state before action t)."""
    env.set_state(initial_state)
    states = np.empty((len(actions), env.scene.state_size))
    for t, a in enumerate(actions):
        states[t] = env.get_state()
        env.step(a)
    return states


def collect_expert_demos(
    task_name: str,
    num_demos: int,
    *,
    seed: int = 0,
    cameras: Sequence[str] | None = None,
    image_size: int = 84,
    max_attempts: int | None = None,
    progress: Callable[[int], None] | None = None,
    task_config: dict | None = None,
) -> tuple[EpisodeSet, int]:
    """`num_demos` successful expert demos (failed attempts are skipped); returns them and the attempt
    count. Demo i is attempt index i of `seed`, so the result does not depend on how it was parallelised."""
    env = TaskEnv(make_task(task_name, **(task_config or {})))
    cams = env.task.cameras if cameras is None else tuple(cameras)
    max_attempts = max_attempts or 3 * num_demos + 10
    episodes: list[Episode] = []
    attempts = 0
    while len(episodes) < num_demos and attempts < max_attempts:
        att = record_expert(
            env, seed, attempts, cameras=cams, image_size=image_size, name=f"demo_{len(episodes)}"
        )
        attempts += 1
        if att.success:
            episodes.append(att.episode)
            if progress:
                progress(1)
    if len(episodes) < num_demos:
        raise RuntimeError(
            f"task {task_name!r}: the expert succeeded {len(episodes)} times in {attempts} attempts, "
            f"fewer than the {num_demos} asked for"
        )
    meta = env.meta()
    meta.cameras = cams
    env.scene.close()
    return EpisodeSet(episodes, meta), attempts


class _Recorder:
    """Accumulates per-step arrays; observation row t is the state before action t (robomimic)."""

    def __init__(self, env: TaskEnv, cameras: Sequence[str], image_size: int) -> None:
        self.env, self.cameras, self.size = env, tuple(cameras), image_size
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.obs: dict[str, list[np.ndarray]] = {}
        self.eef: list[np.ndarray] = []
        self.target: list[np.ndarray] = []
        self.objects: dict[str, list[np.ndarray]] = {n: [] for n in env.task.objects}
        self.signals: dict[str, list[bool]] = {}

    def _observe(self) -> dict[str, np.ndarray]:
        obs = self.env.observe()
        for cam in self.cameras:
            obs[f"{cam}_image"] = self.env.render(cam, self.size, self.size)
        return obs

    def before_step(self, action: np.ndarray) -> None:
        env = self.env
        self.states.append(env.get_state())
        for k, v in self._observe().items():
            self.obs.setdefault(k, []).append(v)
        self.eef.append(env.eef_poses())
        for name, T in env.object_poses().items():
            self.objects[name].append(T)
        for name, on in env.signals().items():
            self.signals.setdefault(name, []).append(on)
        self.actions.append(np.asarray(action, dtype=np.float64))

    def after_step(self) -> None:
        # The controller goal that the action just asked for is MimicGen's target pose.
        self.target.append(self.env.goal_poses())

    def finish(self, name: str, provenance: Provenance) -> Episode:
        env = self.env
        T = len(self.actions)
        actions = np.asarray(self.actions)
        eef = np.asarray(self.eef)  # (T, n_arms, 4, 4)
        target = np.asarray(self.target)
        single = eef.shape[1] == 1
        signals = {k: np.asarray(v, dtype=np.int64) for k, v in self.signals.items()}
        rewards = np.zeros(T)
        if T:
            rewards[-1] = float(env.success())
        dones = np.zeros(T, dtype=np.int64)
        if T:
            dones[-1] = 1
        k = env.dims_per_arm
        gripper = actions[:, [i * k + k - 1 for i in range(len(env.arms))]]
        datagen = DatagenInfo(
            eef_pose=eef[:, 0] if single else eef,
            target_pose=target[:, 0] if single else target,
            object_poses={n: np.asarray(v) for n, v in self.objects.items()},
            gripper_action=gripper,
            subtask_term_signals=signals,
        )
        obs = {k: np.asarray(v) for k, v in self.obs.items()}
        return Episode(
            name=name,
            states=np.asarray(self.states),
            actions=actions,
            rewards=rewards,
            dones=dones,
            obs=obs,
            datagen=datagen,
            provenance=provenance,
        )
