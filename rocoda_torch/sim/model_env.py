"""`ModelFileEnv`: the simulator boundary over a recorded dataset's own model (each demo's `model_file`).

The model is compiled from the recorded MJCF with its asset paths re-pointed (`model_file.py`); arms,
grippers and objects are found from robosuite's naming (`robosuite_names.py`) unless given; cameras and
visual options are robosuite's (collision geoms, group 0, and sites hidden), so that a re-render of a
recorded state matches the recorded frame. Signals are the contact predicates that agree with the recorded
subtask signals and success is the source demos' end configuration (`predicates.py`), unless the user
gives a check; observations are recomputed in the file's own keys (`obs_recipes.py`).

A new scene (`reset`) starts from a source demo's first state with every object placed uniformly inside
the box that the sources' initial positions span (and turned about the vertical where the sources' yaws
vary), apart from each other, and settled.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import mujoco
import numpy as np

from ..episodes import EpisodeMeta, EpisodeSet
from ..io.robomimic import find_key
from .arms import ArmSpec
from .controller import REFRESH_EVERY
from .env import ControlledEnv
from .model_file import load_model
from .obs_recipes import ObsRecipes
from .predicates import EndConfiguration, Grasp, finger_side_geoms, infer_signals
from .robosuite_names import discover_arms, discover_objects, finger_sides, fixture_bodies
from .scene import Scene
from .tasks.base import Subtask

PLACE_TRIES = 200
LEARN_FROM = 20  # source demos that signals, success and observation recipes are learned from
SETTLE_STEPS = 50
YAW_VARIES = math.radians(20)  # sources whose initial yaws spread wider than this had random yaws


class RecordedSceneError(ValueError):
    """A dataset that cannot be simulated: no model_file, states that do not fit it, unknown naming."""


class ModelFileEnv(ControlledEnv):
    def __init__(
        self,
        episodes: EpisodeSet,
        *,
        action_kind: str | None = None,
        asset_roots: Sequence[str] | None = None,
        arms: Mapping[str, ArmSpec] | None = None,
        objects: Mapping[str, str] | Sequence[str] | None = None,
        success: Callable[[Scene], bool] | None = None,
        osc_refresh_every: int = REFRESH_EVERY,
        reflections: bool = True,
    ) -> None:
        where_file = episodes.path or "the episodes"
        if not len(episodes):
            raise RecordedSceneError(f"{where_file}: no demos to build a scene from")
        first = episodes[0]
        xml = first.attrs.get("model_file")
        if xml is None:
            raise RecordedSceneError(
                f"{where_file}, demo {first.name!r}: no 'model_file' attribute; a recorded scene needs the "
                f"demo's MJCF (robosuite, MimicGen and LIBERO store it per demo); without it the data can "
                f"only be served from its recorded frames (no episode stages, cameras the file recorded)"
            )
        xml = xml.decode() if isinstance(xml, bytes) else str(xml)
        self.model_xml = xml
        where = f"{where_file}, demo {first.name!r}, attribute model_file"
        # Its own copy: the compiled model is cached per process, and what a scene changes in it (colours,
        # materials, lights, the reflections below) must stay in this simulator.
        model = copy.copy(load_model(xml, asset_roots, where=where))
        if not reflections:  # rendering only: physics never reads a material
            model.mat_reflectance[:] = 0.0
        self._check_models_agree(episodes, model, asset_roots, where_file)
        state_size = 1 + model.nq + model.nv
        for ep in episodes:
            shape = tuple(np.shape(ep.states))
            if len(shape) != 2 or shape[1] != state_size:
                raise RecordedSceneError(
                    f"{where_file}, demo {ep.name!r}, key 'states': shape {shape} does not fit the model "
                    f"of demo {first.name!r} ([time, qpos, qvel]: 1 + {model.nq} + {model.nv} = "
                    f"{state_size} per step)"
                )
        self.sources = list(episodes)
        meta = episodes.meta
        if arms is None:
            ready = self._ready_poses(model, discover_arms(model, where=where))
            arms = discover_arms(model, ready=ready, where=where)
        names = list(first.datagen.object_poses) if first.datagen and first.datagen.object_poses else None
        if objects is None:
            objects = discover_objects(model, names, where=where)
        scene = Scene(model, arms=arms, objects=objects, fixtures=fixture_bodies(model))
        # robosuite renders without collision geoms (group 0) and sites.
        scene.visual.geomgroup[0] = 0
        scene.visual.sitegroup[:] = 0
        space = meta.action_space
        kind = action_kind or space.kind
        control_hz = float(find_key(meta.env_args, "control_freq") or meta.control_hz or 20.0)
        super().__init__(
            scene,
            action_kind=kind,
            control_hz=control_hz,
            pos_scale=space.pos_scale,
            rot_scale=space.rot_scale,
        )
        for ctrl in self.controllers.values():
            ctrl.refresh_every = int(osc_refresh_every)
        self.source_meta = meta
        self.objects = tuple(scene.object_names)
        self.symmetries = {o: s for o in self.objects if (s := _symmetry(scene, o)) is not None}
        self.cameras = scene.cameras
        sides = {
            a: finger_sides(model, int(model.site_bodyid[model.site(s.tcp_site).id]), s.fingers)
            for a, s in arms.items()
        }
        self._sides = finger_side_geoms(scene, sides)
        learn = self.sources[:LEARN_FROM]
        self.signal_predicates, self.signal_agreement = infer_signals(scene, self._sides, learn)
        self.end_configuration = EndConfiguration.from_sources(scene, learn)
        self.subtasks = self._subtasks_from_signals()
        self._success = success
        self.recipes = ObsRecipes(scene, learn)
        self._initial = [np.asarray(ep.states)[0] for ep in self.sources]
        self._ranges = self._placement_ranges()
        self.set_state(self._initial[0])
        # What a reset starts from besides the state: the controls and activations as they are now, so
        # that a new scene never inherits the previous episode's (a closed gripper settling the objects).
        self._fresh = (self.scene.data.ctrl.copy(), self.scene.data.act.copy())

    # ---- what the scene is ---------------------------------------------------------------------------
    @staticmethod
    def _check_models_agree(episodes: EpisodeSet, model: mujoco.MjModel, roots, where_file: str) -> None:
        """Demos may store different model files (robosuite rebuilds its model at every hard reset); they
        must describe one structure, since states of one demo are set into the model of another."""
        first = episodes[0]
        seen = {first.attrs["model_file"]}
        bodies = [model.body(b).name for b in range(model.nbody)]
        for ep in episodes:
            xml = ep.attrs.get("model_file")
            if xml is None:
                raise RecordedSceneError(f"{where_file}, demo {ep.name!r}: no 'model_file' attribute")
            if xml in seen:
                continue
            seen.add(xml)
            text = xml.decode() if isinstance(xml, bytes) else str(xml)
            other = load_model(text, roots, where=f"{where_file}, demo {ep.name!r}, attribute model_file")
            if (other.nq, other.nv) != (model.nq, model.nv) or [
                other.body(b).name for b in range(other.nbody)
            ] != bodies:
                raise RecordedSceneError(
                    f"{where_file}, demo {ep.name!r}, attribute model_file: its model has another structure "
                    f"than demo {first.name!r}'s (nq {other.nq} vs {model.nq}, nv {other.nv} vs {model.nv}, "
                    f"{other.nbody} vs {model.nbody} bodies); split the file by model to augment it"
                )

    def _ready_poses(self, model: mujoco.MjModel, arms: Mapping[str, ArmSpec]) -> dict[str, np.ndarray]:
        """The mean first-step joint positions of the sources: the pose the recording framework resets to."""
        out = {}
        for name, spec in arms.items():
            idx = [model.jnt_qposadr[model.joint(j).id] for j in spec.joints]
            out[name] = np.mean([np.asarray(ep.states)[0, 1 + np.array(idx)] for ep in self.sources], axis=0)
        return out

    def _subtasks_from_signals(self) -> tuple[Subtask, ...]:
        """MimicGen-style subtasks from the signals that were explained as grasps: each ends when its
        grasp signal first turns on and moves with the grasped object; a last subtask per arm moves with the
        support the last grasped object comes to rest on. Empty when no signal is a grasp (SE3Retarget then
        makes subtasks from the gripper phases)."""
        firsts = {}
        for name, pred in self.signal_predicates.items():
            if not isinstance(pred, Grasp):
                continue
            rises = [
                int(np.argmax(np.asarray(ep.datagen.subtask_term_signals[name]) > 0))
                for ep in self.sources
                if ep.datagen is not None and name in ep.datagen.subtask_term_signals
            ]
            firsts[name] = float(np.mean(rises)) if rises else 0.0
        if not firsts:
            return ()
        out = []
        supports = {p.obj: p.support for p in self.end_configuration.placements}
        for arm in self.arms:
            mine = sorted(
                (n for n in firsts if self.signal_predicates[n].arm == arm), key=lambda n: firsts[n]
            )
            if not mine:
                return ()
            out += [Subtask(arm, n, self.signal_predicates[n].obj) for n in mine]
            last = self.signal_predicates[mine[-1]].obj
            out.append(Subtask(arm, None, supports.get(last) or None))
        return tuple(out)

    def meta(self) -> EpisodeMeta:
        m = self.source_meta
        return EpisodeMeta(
            task=m.task,
            env_name=m.env_name,
            env_args=m.env_args,
            entities=self.scene.entities,
            cameras=m.cameras,
            action_space=self.action_space(),
            control_hz=self.control_hz,
        )

    def episode_attrs(self) -> dict[str, Any]:
        return {"model_file": self.model_xml}

    def describe(self) -> dict[str, Any]:
        """What the library understood of the recorded scene (for `rocoda inspect`)."""
        return {
            "arms": {
                a: {
                    "joints": list(s.joints),
                    "drive": s.drive,
                    "fingers": list(s.fingers),
                    "gripper_actuators": list(s.gripper_actuators),
                    "tool_site": s.tcp_site,
                }
                for a, s in self.scene.arm_specs.items()
            },
            "objects": {e.name: e.body for e in self.scene.entities if e.kind == "object"},
            "cameras": list(self.cameras),
            "signals": {k: p.describe() for k, p in self.signal_predicates.items()},
            "success": self.end_configuration.describe() if self._success is None else ["user check"],
            "recomputable_obs": list(self.recipes.recipes),
            "not_recomputable_obs": list(self.recipes.unexplained),
        }

    # ---- episode control -----------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """A new initial scene drawn from `rng` alone: the same whatever episodes ran before in this
        process (SE3Retarget's trials give the same demos on any number of workers)."""
        m, d = self.model, self.scene.data
        mujoco.mj_resetData(m, d)
        d.ctrl[:], d.act[:] = self._fresh
        state = self._initial[int(rng.integers(len(self._initial)))].copy()
        self.scene.set_state(state)
        drawn = self._draw_placements(rng)
        for name, (pos, quat) in drawn.items():
            self.scene.set_object_pose(name, pos, quat)
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        # Objects settle onto their supports with the arms held where they are.
        held = np.concatenate([c.qpos_idx for c in self.controllers.values()])
        held_dofs = np.concatenate([c.dof_idx for c in self.controllers.values()])
        q_arm = d.qpos[held].copy()
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(m, d)
            d.qpos[held] = q_arm
            d.qvel[held_dofs] = 0.0
        d.time = 0.0
        d.qvel[:] = 0.0
        self.start_episode(self.scene.get_state())
        self.t = 0
        return self.scene.get_state()

    def start_episode(self, state: np.ndarray) -> None:
        """As robosuite resets a robot: the null-space rest pose is the arm's first configuration and the
        gripper command starts at 0 (half open), moving 0.2 a step from there."""
        self.set_state(state)
        for ctrl in self.controllers.values():
            ctrl.q_rest = ctrl.joint_positions()
            if ctrl.spec.gripper_speed is not None:
                ctrl.gripper_now = 0.0

    def _placement_ranges(self) -> dict[str, tuple[np.ndarray, np.ndarray, bool, float]]:
        """Per object: the (lo, hi) box of the sources' initial xy, whether yaw was random, a footprint."""
        out = {}
        for name in self.objects:
            qp = self.scene.object_qpos_slice(name)
            q = np.stack([s[1 : 1 + self.model.nq][qp] for s in self._initial])
            xy = q[:, :2]
            yaw = np.array([_yaw(v[3:7]) for v in q])
            spread = float(np.ptp(np.unwrap(yaw))) if len(yaw) > 1 else 0.0
            out[name] = (xy.min(axis=0), xy.max(axis=0), spread > YAW_VARIES, _footprint(self.scene, name))
        return out

    def _draw_placements(self, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        for _ in range(PLACE_TRIES):
            drawn = {}
            for name, (lo, hi, random_yaw, _) in self._ranges.items():
                pos, quat = self.scene.object_pose(name)
                pos[:2] = rng.uniform(lo, hi)
                if random_yaw:
                    yaw = rng.uniform(-math.pi, math.pi)
                    quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
                drawn[name] = (pos, quat)
            names = list(drawn)
            if all(
                np.linalg.norm(drawn[a][0][:2] - drawn[b][0][:2]) >= self._ranges[a][3] + self._ranges[b][3]
                for i, a in enumerate(names)
                for b in names[i + 1 :]
            ):
                return drawn
        raise RecordedSceneError(
            f"could not place the objects {names} apart inside the sources' ranges in {PLACE_TRIES} draws"
        )

    # ---- readings ------------------------------------------------------------------------------------
    def signals(self) -> dict[str, bool]:
        return {k: bool(p(self.scene, self._sides)) for k, p in self.signal_predicates.items()}

    def success(self) -> bool:
        return (
            bool(self._success(self.scene))
            if self._success is not None
            else self.end_configuration(self.scene)
        )

    def set_render_state(self, state: np.ndarray) -> None:
        """As the recording framework rendered `state` (robosuite 1.5: one physics step earlier)."""
        posed = np.array(state, dtype=np.float64)
        posed[1 : 1 + self.model.nq] = self.recipes.posed(state)
        self.scene.set_pose_state(posed)

    def observations_of(self, states: np.ndarray, eef_poses: np.ndarray) -> dict[str, np.ndarray]:
        """The source file's low-dimensional keys that can be recomputed, along flat states."""
        return self.recipes.compute(states)

    def object_observations_of(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """The keys that depend on object states (what a counterfactual changes), along flat states."""
        keys = [k for k in self.recipes.recipes if self.recipes.depends_on_objects(k)]
        return self.recipes.compute(states, keys)

    def stale_obs_keys(self) -> list[str]:
        """Recorded keys that cannot be recomputed at changed states."""
        return list(self.recipes.unexplained)


def _yaw(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _collision_geoms(scene: Scene, name: str) -> list[int]:
    m = scene.model
    return [g for g in scene.entity_geoms(name) if m.geom_contype[g] or m.geom_conaffinity[g]]


def _footprint(scene: Scene, name: str) -> float:
    """Radius of the object's collision geoms' extent in the horizontal plane (its own frame)."""
    m = scene.model
    geoms = _collision_geoms(scene, name)
    if not geoms:
        return 0.02
    return float(max(np.linalg.norm(m.geom_pos[g][:2]) + m.geom_rbound[g] * 0.75 for g in geoms))


def _symmetry(scene: Scene, name: str) -> int | str | None:
    """A single box with a square footprint looks the same every quarter turn, a single upright cylinder
    from every angle; other objects are taken as having no symmetry."""
    m = scene.model
    geoms = _collision_geoms(scene, name)
    if len(geoms) != 1:
        return None
    g = geoms[0]
    kind, size = int(m.geom_type[g]), m.geom_size[g]
    upright = np.allclose(np.abs(m.geom_quat[g]), [1, 0, 0, 0], atol=1e-6)
    if kind == int(mujoco.mjtGeom.mjGEOM_BOX) and upright and abs(size[0] - size[1]) < 1e-6:
        return 4
    if kind == int(mujoco.mjtGeom.mjGEOM_CYLINDER) and upright:
        return 0
    return None
