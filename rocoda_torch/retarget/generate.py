"""SE(3)-equivariant demo generation (MimicGen's method), executed and checked in MuJoCo.

One trial: draw a new scene from `(seed, trial)`; for each arm's subtasks in order, pick a source segment,
move its commanded end-effector poses with the subtask's target object (`T_obj_new T_obj_src^-1`), bridge
into it from the last commanded pose, and drive the arm along it closed-loop (delta or absolute
end-effector actions, or joint positions through batched IK). A subtask whose signal does not turn on
within a grace period fails the trial; a trial succeeds when the task does. Coordinated subtasks of several
arms (same `sync` label) wait for each other, come from one source demo and move with one transform.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..episodes import DatagenInfo, Episode, Provenance
from ..geometry import matrix_to_axis_angle
from ..sim.env import ControlledEnv
from ..sim.kinematics import ArmKinematics
from ..sim.scene import Scene
from ..sim.tasks.base import Subtask
from .poses import bridge_steps, interpolate, pose_distance, symmetric_transform, transform_path
from .sources import SourceDemo, subtask_bounds

STREAM = 0x5E3  # random stream id of retargeting
SELECTIONS = ("random", "nearest")
WAIT_FOR_HAND = ("torque_arms", "always", "never")


MAX_HELD_SHIFT = 0.03  # metres: a larger in-hand difference is another grasp, not an offset to correct
MAX_HELD_TURN = 0.5  # radians


def _small(C: np.ndarray) -> bool:
    dp, dr = pose_distance(C, np.eye(4))
    return dp < MAX_HELD_SHIFT and dr < MAX_HELD_TURN


@dataclass(frozen=True)
class RetargetConfig:
    selection: str = "nearest"  # or "random"
    top_k: int = 3  # 'nearest' picks uniformly among the k closest source poses of the target object
    rot_weight: float = 0.1  # metres per radian in the 'nearest' cost
    upright: bool = True  # transforms turn paths about the vertical only (see retarget.poses.keep_upright)
    per_subtask: bool = False  # MimicGen's default: one source demo for the whole trial
    # Random shift of each subtask end past its signal (MimicGen uses 10..20 on Stack): the release and
    # lift after a placement then move with the support they belong to, not with the next target.
    offset_range: tuple[int, int] = (10, 20)
    interp_steps: int = 5  # minimum bridge length
    interp_speed: float = 0.03  # metres per step at most while bridging
    interp_rot_speed: float = 0.15  # radians per step at most while bridging
    action_noise: float = 0.05  # std of Gaussian noise on normalised delta actions (not the gripper)
    grace_steps: int = 15  # steps after a segment ends for its subtask signal to turn on
    # A kept trial must still succeed at its last state (a tower knocked over after it stood is a failure);
    # False keeps MimicGen's rule, success at any step.
    require_final_success: bool = True
    final_hold_steps: int = 5  # steps holding the last pose after the last segment, for the task to settle
    max_steps_factor: float = 2.0  # a trial may run this many times the longest source demo
    # A segment that starts with an object in the hand (its previous subtask grasped it) is also corrected
    # for how that object sits in the hand compared with the source at the same moment, so the object, not
    # just the hand, follows the source's path relative to the target: a few millimetres of grasp offset
    # decide a tight insertion. False is MimicGen's behaviour (the hand's path only).
    held_object_correction: bool = True
    # The path waits for the hand: while an arm is further from its commanded pose than the source was from
    # its own at that step, plus `max_lag` metres (or `max_lag_rot` radians), the next poses are held back,
    # for every arm at once (at most `max_wait` steps in a row). A moved path can be longer than the
    # source's, and a compliant, torque-driven arm then falls behind a path recorded at its top speed and
    # opens the gripper before it is there. "torque_arms" waits in scenes with such an arm (robosuite's);
    # position-servo arms (the built-in Panda) keep up, and waiting there only costs time (measured:
    # docs/retarget.md). "never" is MimicGen's timing, one source step per control step.
    wait_for_hand: str = "torque_arms"  # or "always", "never"
    max_lag: float = 0.02
    max_lag_rot: float = 0.2
    max_lag_at_gripper: float = 0.005  # metres, before a step that opens or closes the gripper
    max_wait: int = 10

    def __post_init__(self) -> None:
        if self.wait_for_hand not in WAIT_FOR_HAND:
            raise ValueError(f"wait_for_hand must be one of {WAIT_FOR_HAND}, got {self.wait_for_hand!r}")
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, got {self.selection!r}")
        lo, hi = self.offset_range
        if lo > hi:
            raise ValueError(f"offset_range must be (low, high) with low <= high, got {self.offset_range}")


@dataclass
class Trial:
    index: int
    success: bool
    cause: str  # "" on success, else why it failed
    steps: int
    episode: Episode | None = None  # only for successes
    segments: list[dict] = field(default_factory=list)


@dataclass
class _ArmState:
    subtasks: list[Subtask]
    k: int = 0
    # (pose, gripper, joint targets or None, subtask index or -1, tracking or None, held or None); tracking
    # is (object, its source pose, the source target pose) for a path that follows a moving object; held is
    # (object, its in-hand pose in the source at this step or None, the pose before the held correction).
    queue: list[tuple] = field(default_factory=list)
    last_target: np.ndarray | None = None
    last_grip: float = -1.0
    last_q: np.ndarray | None = None
    correction: np.ndarray | None = None  # the last held-object correction measured
    allowed_lag: tuple[float, float] | None = None  # (metres, radians) behind the last commanded pose

    @property
    def finished(self) -> bool:
        return self.k >= len(self.subtasks) and not self.queue


class Retargeter:
    def __init__(
        self,
        env: ControlledEnv,
        sources: list[SourceDemo],
        subtasks: tuple[Subtask, ...],
        config: RetargetConfig,
        *,
        pose_sampler: Callable[[Scene, np.random.Generator], None] | None = None,
    ):
        if not sources:
            raise ValueError("retargeting needs at least one source demo")
        self.env, self.sources, self.config = env, sources, config
        self.pose_sampler = pose_sampler
        # Only signals the task itself reports can be checked during a trial (phase-end signals of
        # subtasks made from causal phases exist in the sources only).
        self._checkable = set(env.signals())
        self.arms = env.arms
        self.arm_subtasks = {arm: [s for s in subtasks if s.arm == arm] for arm in self.arms}
        for arm, subs in self.arm_subtasks.items():
            if not subs:
                raise ValueError(f"no subtasks declared for arm {arm!r}")
        self.sync_groups: dict[str, list[tuple[str, int]]] = {}
        for arm, subs in self.arm_subtasks.items():
            for k, s in enumerate(subs):
                if s.sync:
                    self.sync_groups.setdefault(s.sync, []).append((arm, k))
        self.kin = {}
        if env.action_kind == "joint":
            scene = env.scene
            self.kin = {a: ArmKinematics(scene.model, scene.arm_specs[a]) for a in self.arms}
        self.max_steps = int(config.max_steps_factor * max(s.length for s in sources))
        torque = any(c.torque for c in env.controllers.values())
        self._waits = config.wait_for_hand == "always" or (config.wait_for_hand == "torque_arms" and torque)
        self.causes: Counter = Counter()

    # ---- one trial -----------------------------------------------------------------------------------
    def attempt(
        self, seed: int, trial: int, *, initial_state: np.ndarray | None = None, source: int | None = None
    ) -> Trial:
        """Trial `trial` of run `seed`. `initial_state` replaces the drawn scene and `source` fixes the
        source demo (both for checks: retargeting a demo onto its own scene must reproduce it)."""
        cfg, env = self.config, self.env
        rng = np.random.default_rng([seed, trial, STREAM])
        env.reset(rng)
        if self.pose_sampler is not None:
            self.pose_sampler(env.scene, rng)
            env.set_state(env.get_state())  # forward the new poses and let every goal start from them
        if initial_state is not None:
            env.start_episode(initial_state)
        lo, hi = cfg.offset_range
        self._offsets = {
            arm: [int(rng.integers(lo, hi + 1)) for _ in subs] for arm, subs in self.arm_subtasks.items()
        }
        self._bounds: dict[int, dict[str, list[tuple[int, int]]]] = {}
        self._sync: dict[str, dict] = {}
        self._waited = {"path": 0, "gripper": 0}  # steps waited for a lagging arm since it caught up
        self._fixed_source = source is not None
        self._trial_source: int | None = source  # the one source of every arm when not per_subtask
        arms = {arm: _ArmState(list(subs)) for arm, subs in self.arm_subtasks.items()}
        for arm, st in arms.items():
            st.last_target = env.controllers[arm].eef_pose()
            st.last_q = env.controllers[arm].joint_positions()
        rec = _Record()
        checks: list[tuple[str, str, int]] = []  # (arm, signal, deadline step)
        segments: list[dict] = []
        ever_success = False
        step = 0
        cause = ""
        signals = env.signals()
        hold_left = cfg.final_hold_steps
        while step < self.max_steps:
            failure = self._plan(arms, rng, step, segments)
            if failure:
                cause = failure
                break
            if all(st.finished for st in arms.values()):
                if hold_left == 0:
                    break
                hold_left -= 1
            action, targets = self._act(arms, rng, checks, step)
            if action is None:
                cause = "no IK solution while following a moving target"
                break
            rec.before(env, action, targets, signals)
            env.step(action)
            step += 1
            signals = env.signals()
            if not cfg.require_final_success:  # success at any step (MimicGen's rule); else at the end
                ever_success |= self._succeeded(signals)
            cause = self._check(checks, signals, step)
            if cause:
                break
        else:
            cause = "ran out of steps"
        success = not cause and (self._succeeded(signals) if cfg.require_final_success else ever_success)
        if not cause and not success:
            cause = "task not achieved"
        self.causes[cause or "success"] += 1
        episode = rec.episode(env, f"trial_{trial}", segments, seed, trial) if success else None
        return Trial(trial, success, cause, step, episode, segments)

    # ---- planning ------------------------------------------------------------------------------------
    def _plan(self, arms: dict[str, _ArmState], rng, step: int, segments: list[dict]) -> str:
        """Give every idle arm its next subtask; coordinated ones go through `_plan_sync`."""
        for arm, st in arms.items():
            if st.queue or st.k >= len(st.subtasks):
                continue
            sub = st.subtasks[st.k]
            if sub.sync is None:
                failure = self._plan_single(arm, st, rng, segments)
            else:
                failure = self._plan_sync(sub.sync, arm, arms, rng, segments)
            if failure:
                return failure
        return ""

    def _plan_single(self, arm: str, st: _ArmState, rng, segments: list[dict]) -> str:
        sub = st.subtasks[st.k]
        i = self._select(arm, st, sub, rng)
        s, e = self._bounds_of(i)[arm][st.k]
        T = self._transform(sub.target, self.sources[i], s)
        C = self._held_correction(arm, st, i, s) if self.config.held_object_correction else None
        return self._enqueue(arm, st, i, s, e, T, segments, correction=C, held=st.subtasks[st.k - 1].target)

    def _held_correction(self, arm: str, st: _ArmState, i: int, s: int) -> np.ndarray | None:
        """Right-multiplied onto the segment's hand poses: puts the object held now where the source's
        held object was relative to the hand at step s (of the poses its symmetry makes equivalent, the
        nearest). None when nothing is held, or when the two grasps differ too much to be the same grasp."""
        if st.k == 0:
            return None
        obj = st.subtasks[st.k - 1].target
        src = self.sources[i]
        a = self.arms.index(arm)
        if obj not in self.env.objects or src.gripper[s, a] <= 0 or st.last_grip <= 0:
            return None
        scene = self.env.scene
        fingers = scene.arm_specs[arm].finger_bodies
        if not fingers or not all(
            scene.geoms_in_contact(scene.body_geoms(f), scene.entity_geoms(obj)) for f in fingers
        ):
            return None
        held_now = np.linalg.solve(self.env.controllers[arm].eef_pose(), scene.object_pose_matrix(obj))
        held_src = np.linalg.solve(src.eef[s, a], src.objects[obj][s])
        C = symmetric_transform(held_src, held_now, self.env.symmetries.get(obj))
        return C if _small(C) else None

    def _held_now(self, arm: str, obj: str, held_src: np.ndarray) -> np.ndarray | None:
        """The held-object correction at this step (see `_held_correction`), from the source's in-hand
        pose at the matching source step; None once the fingers no longer hold the object."""
        scene = self.env.scene
        fingers = scene.arm_specs[arm].finger_bodies
        if not all(scene.geoms_in_contact(scene.body_geoms(f), scene.entity_geoms(obj)) for f in fingers):
            return None
        held_now = np.linalg.solve(self.env.controllers[arm].eef_pose(), scene.object_pose_matrix(obj))
        C = symmetric_transform(held_src, held_now, self.env.symmetries.get(obj))
        return C if _small(C) else None

    def _plan_sync(self, label: str, arm: str, arms: dict[str, _ArmState], rng, segments: list[dict]) -> str:
        """A coordinated subtask, from one source demo. Its members' segments start at different source
        times; the shared part begins at the latest start `t_c`. An arm that starts earlier first plays
        its own part up to `t_c` (moved with its own target: for a giver carrying an object to a meeting
        point, the world) and waits there; once every member is waiting, all of them bridge into the
        shared part, moved by one transform from the group's target object, and run it in lock step."""
        members = self.sync_groups[label]
        sync = self._sync.get(label)
        if sync is None:
            lead_arm, lead_k = next(
                ((a, k) for a, k in members if self._member_target(arms, a, k)), members[0]
            )
            i = self._select(lead_arm, arms[lead_arm], arms[lead_arm].subtasks[lead_k], rng)
            bounds = self._bounds_of(i)
            sync = {
                "source": i,
                "start": max(bounds[a][k][0] for a, k in members),
                "target": self._member_target(arms, lead_arm, lead_k),
                "waiting": set(),
            }
            self._sync[label] = sync
        i, t_c = sync["source"], sync["start"]
        k = arms[arm].k
        if arm not in sync["waiting"]:
            sync["waiting"].add(arm)
            s, _ = self._bounds_of(i)[arm][k]
            if s < t_c:
                sub = arms[arm].subtasks[k]
                T = self._transform(sub.target, self.sources[i], s)
                return self._enqueue(arm, arms[arm], i, s, t_c, T, segments, advance=False)
        everyone_waits = all(
            a in sync["waiting"] and not arms[a].queue and arms[a].k == kk for a, kk in members
        )
        if not everyone_waits:
            return ""  # this arm holds its last target until the others get here
        target = sync["target"]
        T = self._transform(target, self.sources[i], t_c)
        ends = {a: self._bounds_of(i)[a][kk][1] for a, kk in members}
        # Bridges of different lengths are padded so that the arms enter the shared part together.
        bridges = {a: self._bridge_len(a, arms[a], self._path(a, i, t_c, ends[a], T)[0]) for a, _ in members}
        longest = max(bridges.values())
        for a, _ in members:
            # An arm that does not hold the shared object follows it as it moves (a receiver reaching for
            # an object that sags in the giver's fingers); the holder moves with the transform of now.
            track = target if target is not None and not self.env.scene.in_contact(a, target) else None
            failure = self._enqueue(
                a, arms[a], i, t_c, ends[a], T, segments, pad=longest - bridges[a], track=track
            )
            if failure:
                return failure
        return ""

    def _member_target(self, arms: dict[str, _ArmState], arm: str, k: int) -> str | None:
        target = arms[arm].subtasks[k].target
        return target if target in self.env.objects else None

    def _select(self, arm: str, st: _ArmState, sub: Subtask, rng) -> int:
        cfg = self.config
        if self._trial_source is not None and (not cfg.per_subtask or self._fixed_source):
            return self._trial_source
        n = len(self.sources)
        if cfg.selection == "random" or sub.target not in self.env.objects:
            i = int(rng.integers(n))
        else:
            now = self.env.scene.object_pose_matrix(sub.target)
            costs = []
            for j, src in enumerate(self.sources):
                s, _ = self._bounds_of(j)[arm][st.k]
                dp, dr = pose_distance(now, src.objects[sub.target][s])
                costs.append(dp + cfg.rot_weight * dr)
            best = np.argsort(costs, kind="stable")[: min(cfg.top_k, n)]
            i = int(best[rng.integers(len(best))])
        self._trial_source = i
        return i

    def _bounds_of(self, i: int) -> dict[str, list[tuple[int, int]]]:
        if i not in self._bounds:
            src = self.sources[i]
            self._bounds[i] = {
                arm: subtask_bounds(src, subs, self._offsets[arm]) for arm, subs in self.arm_subtasks.items()
            }
        return self._bounds[i]

    def _transform(
        self, target: str | None, src: SourceDemo | None, s: int, *, src_pose: np.ndarray | None = None
    ) -> np.ndarray:
        """Moves the source path with the target object (whose source pose is `src_pose`, or the source's
        at step s); fixtures and no target do not move: identity."""
        if target is None or target not in self.env.objects:
            return np.eye(4)
        order = self.env.symmetries.get(target)
        source_pose = src.objects[target][s] if src_pose is None else src_pose
        return symmetric_transform(
            self.env.scene.object_pose_matrix(target), source_pose, order, upright=self.config.upright
        )

    def _path(
        self, arm: str, i: int, s: int, e: int, T: np.ndarray, correction: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        src = self.sources[i]
        a = self.arms.index(arm)
        poses = transform_path(T, src.target[s:e, a])
        if correction is not None:
            poses = poses @ correction
        return poses, src.gripper[s:e, a]

    def _bridge_len(self, arm: str, st: _ArmState, path: np.ndarray) -> int:
        """Steps bridging the last commanded pose into `path`; none when the gap is no larger than one
        step of the path itself (retargeting a demo onto its own scene then adds nothing)."""
        cfg = self.config
        dp, dr = pose_distance(st.last_target, path[0])
        step_p, step_r = pose_distance(path[0], path[1]) if len(path) > 1 else (0.0, 0.0)
        if dp <= max(step_p, 1e-4) * 1.0001 and dr <= max(step_r, 1e-3) * 1.0001:
            return 0
        return bridge_steps(st.last_target, path[0], cfg.interp_steps, cfg.interp_speed, cfg.interp_rot_speed)

    def _enqueue(
        self,
        arm: str,
        st: _ArmState,
        i: int,
        s: int,
        e: int,
        T: np.ndarray,
        segments: list[dict],
        pad: int = 0,
        advance: bool = True,
        track: str | None = None,
        correction: np.ndarray | None = None,
        held: str | None = None,
    ) -> str:
        """Queue the bridge into source steps [s, e) moved by T (then by `correction` in the hand's frame),
        then those steps. `advance=False` queues a lead-in that does not finish the subtask (no signal is
        checked at its end)."""
        poses, grips = self._path(arm, i, s, e, T, correction)
        n_bridge = self._bridge_len(arm, st, poses)
        bridge = interpolate(st.last_target, poses[0], n_bridge)
        hold = np.repeat(st.last_target[None], pad, axis=0)
        all_poses = np.concatenate((hold, bridge, poses))
        all_grips = np.concatenate((np.full(pad + n_bridge, st.last_grip), grips))
        tracks: list = [None] * len(all_poses)
        if track is not None:
            src = self.sources[i]
            a = self.arms.index(arm)
            lead = pad + n_bridge
            for j in range(e - s):
                tracks[lead + j] = (track, src.objects[track][s + j], src.target[s + j, a])
        # With an object in the hand (and end-effector actions), the correction is renewed every step while
        # the source's gripper stays closed: the fingers are servoed apart and the object shifts in them as
        # the arm accelerates, so the grasp is measured again, as a teleoperator watching it would.
        helds: list = [None] * len(all_poses)
        if correction is not None and held is not None and not self.kin:
            src = self.sources[i]
            a = self.arms.index(arm)
            base = all_poses @ np.linalg.inv(correction)
            lead = pad + n_bridge
            for j in range(len(all_poses)):
                t = s + max(0, j - lead)
                # Measured while the source still holds it; after the release the last correction stays.
                held_src = None
                if src.gripper[t, a] > 0:
                    held_src = np.linalg.solve(src.eef[t, a], src.objects[held][t])
                helds[j] = (held, held_src, base[j])
            st.correction = correction
        # How far the source's hand was from its commanded pose at each step: the lag the path allows.
        src, a = self.sources[i], self.arms.index(arm)
        lead = pad + n_bridge
        steps = [s + max(0, j - lead) for j in range(len(all_poses))]
        lags = [pose_distance(src.eef[t, a], src.target[t, a]) for t in steps]
        qs = [None] * len(all_poses)
        if self.kin:
            # Tracked steps get their joint targets when they are reached (their pose is not known yet).
            fixed = [j for j, tr in enumerate(tracks) if tr is None]
            res = self._ik(arm, st, all_poses[fixed]) if fixed else np.zeros((0, self.kin[arm].dof))
            if res is None:
                return f"{arm}: no IK solution for subtask {st.k}"
            for j, q in zip(fixed, res, strict=True):
                qs[j] = q
        k = st.k
        tag = k if advance else -1
        st.queue = [
            (p, float(g), q, tag, tr, h, lag)
            for p, g, q, tr, h, lag in zip(all_poses, all_grips, qs, tracks, helds, lags, strict=True)
        ]
        if advance:
            st.k += 1
        segments.append(
            {
                "arm": arm,
                "subtask": k,
                "signal": st.subtasks[k].signal,
                "target": st.subtasks[k].target,
                "source": self.sources[i].name,
                "start": int(s),
                "end": int(e),
                "bridge_steps": int(pad + n_bridge),
                "transform": np.round(T, 12).tolist(),
                "held_correction": None if correction is None else np.round(correction, 12).tolist(),
            }
        )
        return ""

    def _ik_one(self, arm: str, st: _ArmState, pose: np.ndarray) -> np.ndarray | None:
        res = self.kin[arm].ik(pose[None], np.random.default_rng(0), initial=st.last_q[None])
        return res.q[0] if res.converged[0] else None

    def _ik(self, arm: str, st: _ArmState, poses: np.ndarray, chunk: int = 16) -> np.ndarray | None:
        """Joint targets along a pose path, chunk by chunk from the last solution (one IK branch)."""
        out = []
        q = st.last_q
        for c in range(0, len(poses), chunk):
            goals = poses[c : c + chunk]
            res = self.kin[arm].ik(goals, np.random.default_rng(0), initial=np.tile(q, (len(goals), 1)))
            if not res.converged.all():
                return None
            out.append(res.q)
            q = res.q[-1]
        return np.concatenate(out)

    # ---- acting --------------------------------------------------------------------------------------
    def _turn_pose(self, st: _ArmState) -> tuple[np.ndarray, np.ndarray | None, tuple[float, float]] | None:
        """(pose, joint target, allowed lag) of the next queued step when it opens or closes the gripper and
        its pose is known before it is reached (not a tracked step); else None."""
        if not st.queue:
            return None
        pose, grip, q, _, track, held, lag = st.queue[0]
        if np.sign(grip) == np.sign(st.last_grip) or track is not None:
            return None
        if held is not None:
            if held[1] is not None:
                return None  # its correction is measured when it is reached
            pose = held[2] @ st.correction
        return pose, q, lag

    def _lagging(self, arms: dict[str, _ArmState]) -> tuple[bool, bool]:
        """(some arm with poses still queued is further behind its commanded pose than allowed, one of
        those is about to open or close its gripper). Before a gripper change the hand is compared with the
        pose the change happens at, within `max_lag_at_gripper`: a grasp or a release a few cm off fails."""
        cfg = self.config
        lagging = at_gripper = False
        for arm, st in arms.items():
            if not st.queue or st.allowed_lag is None:
                continue
            turn = self._turn_pose(st)
            goal, (lag_p, lag_r) = (st.last_target, st.allowed_lag) if turn is None else (turn[0], turn[2])
            dp, dr = pose_distance(self.env.controllers[arm].eef_pose(), goal)
            tol_p = cfg.max_lag if turn is None else cfg.max_lag_at_gripper
            if dp > lag_p + tol_p or dr > lag_r + cfg.max_lag_rot:
                lagging = True
                at_gripper |= turn is not None
        return lagging, at_gripper

    def _act(self, arms: dict[str, _ArmState], rng, checks: list, step: int) -> tuple[np.ndarray, np.ndarray]:
        parts, targets = [], []
        hold = False
        if self._waits:
            lagging, at_gripper = self._lagging(arms)
            # Waits along the path and before a gripper change have a budget each; a budget is renewed
            # when the hands catch up (or the gripper changed). A spent one means the hand is held off its
            # pose (pressing on an object, say): the path goes on without waiting.
            key = "gripper" if at_gripper else "path"
            if not lagging:
                self._waited = dict.fromkeys(self._waited, 0)
            elif self._waited[key] < self.config.max_wait:
                hold = True
                self._waited[key] += 1
                # The wait is not the arm's fault: the subtask deadlines move with it.
                checks[:] = [(a, sig, deadline + 1) for a, sig, deadline in checks]
        for arm in self.arms:
            st = arms[arm]
            ctrl = self.env.controllers[arm]
            turn = self._turn_pose(st) if hold else None
            if turn is not None:  # waiting to open or close the gripper: go to where that happens first
                st.last_target = turn[0]
                if turn[1] is not None:
                    st.last_q = turn[1]
            if st.queue and not hold:
                pose, grip, q, k, track, held, st.allowed_lag = st.queue.pop(0)
                if np.sign(grip) != np.sign(st.last_grip):
                    self._waited["gripper"] = 0
                if held is not None:
                    C = self._held_now(arm, held[0], held[1]) if held[1] is not None else None
                    if C is not None:
                        st.correction = C
                    pose = held[2] @ st.correction
                if track is not None:
                    pose = self._transform(track[0], None, 0, src_pose=track[1]) @ track[2]
                    if self.kin:
                        q = self._ik_one(arm, st, pose)
                        if q is None:
                            return None, None
                st.last_target, st.last_grip = pose, grip
                if q is not None:
                    st.last_q = q
                if k >= 0 and (not st.queue or st.queue[0][3] != k):
                    signal = st.subtasks[k].signal
                    if signal is not None and signal in self._checkable:
                        checks.append((arm, signal, step + self.config.grace_steps))
            pose, grip = st.last_target, st.last_grip
            kind = self.env.action_kind
            if kind == "delta_eef":
                delta = ctrl.goal_to_delta(pose)
                if self.config.action_noise > 0:
                    delta = np.clip(delta + rng.normal(0.0, self.config.action_noise, 6), -1.0, 1.0)
                parts.append(np.concatenate((delta, [grip])))
            elif kind == "abs_eef":
                parts.append(np.concatenate((pose[:3, 3], matrix_to_axis_angle(pose[:3, :3]), [grip])))
            else:
                parts.append(np.concatenate((st.last_q, [grip])))
            targets.append(pose)
        return np.concatenate(parts), np.stack(targets)

    def _succeeded(self, signals: dict[str, bool]) -> bool:
        names = self.env.success_signals
        return all(signals[n] for n in names) if names else self.env.success()

    def _check(self, checks: list, signals: dict[str, bool], step: int) -> str:
        for item in list(checks):
            arm, signal, deadline = item
            if signals.get(signal, False):
                checks.remove(item)
            elif step >= deadline:
                return f"{arm}: subtask '{signal}' not achieved"
        return ""


class _Record:
    """Per-step arrays of a trial, turned into an Episode only when the trial succeeds."""

    def __init__(self) -> None:
        self.states, self.actions, self.eef, self.targets = [], [], [], []
        self.signals: dict[str, list[bool]] = {}

    def before(
        self, env: ControlledEnv, action: np.ndarray, targets: np.ndarray, signals: dict[str, bool]
    ) -> None:
        """Row t: the state action t is taken in, with its signals (as recorded expert demos have them)."""
        self.states.append(env.get_state())
        self.actions.append(action)
        self.eef.append(env.eef_poses())
        self.targets.append(targets)
        for k, v in signals.items():
            self.signals.setdefault(k, []).append(v)

    def episode(self, env: ControlledEnv, name: str, segments: list[dict], seed: int, trial: int) -> Episode:
        states = np.asarray(self.states)
        actions = np.asarray(self.actions)
        eef = np.asarray(self.eef)
        targets = np.asarray(self.targets)
        single = eef.shape[1] == 1
        k = env.dims_per_arm
        T = len(actions)
        rewards = np.zeros(T)
        rewards[-1] = float(env.success())
        dones = np.zeros(T, dtype=np.int64)
        dones[-1] = 1
        datagen = DatagenInfo(
            eef_pose=eef[:, 0] if single else eef,
            target_pose=targets[:, 0] if single else targets,
            object_poses=env.object_poses_of(states),
            gripper_action=actions[:, [i * k + k - 1 for i in range(len(env.arms))]],
            subtask_term_signals={n: np.asarray(v, dtype=np.int64) for n, v in self.signals.items()},
        )
        return Episode(
            name=name,
            states=states,
            actions=actions,
            rewards=rewards,
            dones=dones,
            obs=env.observations_of(states, eef),
            datagen=datagen,
            attrs=env.episode_attrs(),
            provenance=Provenance(
                source_file="",
                source_demo=",".join(dict.fromkeys(s["source"] for s in segments)),
                augmentation="SE3Retarget",
                params={"trial": trial, "action_kind": env.action_kind, "segments": segments},
                seed=seed,
            ),
        )
