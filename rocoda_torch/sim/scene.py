"""`Scene`: one MuJoCo model and its data, seen as named entities (arms, objects, fixtures).

The flat state is robosuite's `[time, qpos, qvel]`. Poses are position (3,) + quaternion wxyz, or 4x4
matrices. Rendering is offscreen (set MUJOCO_GL=egl or osmesa on a machine without a display).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from ..episodes import Entity
from .arms import ArmSpec


@dataclass(frozen=True)
class Contact:
    """One contact between two entities; `depth` > 0 is penetration in metres."""

    entity1: str
    entity2: str
    geom1: str
    geom2: str
    depth: float
    pos: np.ndarray


class Scene:
    """Named access to a MuJoCo model: state, entity poses, contacts and cameras.

    `arms` maps an arm's entity name to its `ArmSpec`; `objects` names bodies with a free joint (or maps
    object names to such bodies, as robosuite's `cubeA` -> `cubeA_main`); `fixtures` names static bodies.
    Every geom belongs to the entity whose body tree holds it, or to '' (the world) if none does.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        arms: Mapping[str, ArmSpec],
        objects: Sequence[str] | Mapping[str, str] = (),
        fixtures: Sequence[str] = (),
    ) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.arm_specs: dict[str, ArmSpec] = dict(arms)
        for spec in self.arm_specs.values():
            spec.check(model)
        object_bodies = dict(objects) if isinstance(objects, Mapping) else {n: n for n in objects}
        self.entities = (
            tuple(Entity(n, "arm", self.arm_specs[n].hand) for n in arms)
            + tuple(Entity(n, "object", b) for n, b in object_bodies.items())
            + tuple(Entity(n, "fixture", n) for n in fixtures)
        )
        self._entity_index = {e.name: i for i, e in enumerate(self.entities)}
        self._object_qpos = {}
        self._object_qvel = {}
        for name, body_name in object_bodies.items():
            body = self._id(mujoco.mjtObj.mjOBJ_BODY, body_name)
            jnt = model.body_jntadr[body]
            if jnt < 0 or model.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
                raise ValueError(f"object {name!r} must be a body with a free joint")
            self._object_qpos[name] = int(model.jnt_qposadr[jnt])
            self._object_qvel[name] = int(model.jnt_dofadr[jnt])
        self._articulations = {n: self._inner_joints(b) for n, b in object_bodies.items()}
        for name in fixtures:
            self._id(mujoco.mjtObj.mjOBJ_BODY, name)
        self.geom_entity = self._geom_entities()
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._geom_cache: dict[tuple, np.ndarray] = {}
        self._camera_names: tuple[str, ...] | None = None
        self.shadows = False
        # Which geom and site groups are drawn; recorded scenes set their framework's choice (robosuite
        # hides collision geoms, group 0, and every site).
        self.visual = mujoco.MjvOption()
        mujoco.mj_forward(model, self.data)

    # ---- names and ids -------------------------------------------------------------------------------
    def _id(self, kind: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(self.model, kind, name)
        if i < 0:
            raise KeyError(f"model has no {kind.name[6:].lower()} named {name!r}")
        return i

    def body_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_BODY, name)

    def _geom_entities(self) -> np.ndarray:
        """Entity index per geom (-1 for the world), found by walking each geom's body up to its root."""
        m = self.model
        root_entity = {}
        for e in self.entities:
            if e.kind == "arm":
                root_entity[self.body_id(self.arm_specs[e.name].base)] = self._entity_index[e.name]
            else:
                root_entity[self.body_id(e.body or e.name)] = self._entity_index[e.name]
        out = np.full(m.ngeom, -1, dtype=np.int64)
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b != 0 and b not in root_entity:
                b = int(m.body_parentid[b])
            out[g] = root_entity.get(b, -1)
        return out

    @property
    def entity_names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.entities)

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(self._object_qpos)

    # ---- flat state ----------------------------------------------------------------------------------
    @property
    def state_size(self) -> int:
        return 1 + self.model.nq + self.model.nv

    def get_state(self) -> np.ndarray:
        d = self.data
        return np.concatenate(([d.time], d.qpos, d.qvel))

    def set_state(self, state: np.ndarray) -> None:
        """Set `[time, qpos, qvel]` and recompute positions; the solver warm start is cleared so that the
        next step depends on the state alone (replays from a recorded state are bit-exact)."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_size,):
            raise ValueError(f"state must have shape ({self.state_size},), got {state.shape}")
        m, d = self.model, self.data
        d.time = state[0]
        d.qpos[:] = state[1 : 1 + m.nq]
        d.qvel[:] = state[1 + m.nq :]
        d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(m, d)

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    def set_pose_state(self, state: np.ndarray) -> None:
        """Set `[time, qpos, qvel]` computing only positions (kinematics, cameras, lights): enough to
        render, and cheaper than `set_state`. Call `set_state` before stepping or reading dynamics."""
        m, d = self.model, self.data
        d.time = state[0]
        d.qpos[:] = state[1 : 1 + m.nq]
        d.qvel[:] = state[1 + m.nq :]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)

    def detect_contacts(self, state: np.ndarray) -> np.ndarray:
        """Contacts at `state` as `contact_pairs()` gives them, computing only what collision detection
        needs (kinematics and collision, not dynamics): the fast path for validating many states. Leaves
        the data's dynamics stale: call `set_state` before stepping or reading velocities."""
        m, d = self.model, self.data
        d.qpos[:] = state[1 : 1 + m.nq]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        return self.contact_pairs()

    # ---- poses ---------------------------------------------------------------------------------------
    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion wxyz) of an object, read from its free joint."""
        a = self._object_qpos[self._check_object(name)]
        q = self.data.qpos
        return q[a : a + 3].copy(), q[a + 3 : a + 7].copy()

    def set_object_pose(self, name: str, pos, quat, *, zero_velocity: bool = True) -> None:
        """Place an object; call `forward()` (or `set_state`) before reading derived quantities."""
        a = self._object_qpos[self._check_object(name)]
        quat = np.asarray(quat, dtype=np.float64)
        norm = np.linalg.norm(quat)
        if not np.isfinite(norm) or abs(norm - 1.0) > 1e-6:
            raise ValueError(f"quaternion for {name!r} must be unit (wxyz), got norm {norm}")
        self.data.qpos[a : a + 3] = pos
        self.data.qpos[a + 3 : a + 7] = quat
        if zero_velocity:
            v = self._object_qvel[name]
            self.data.qvel[v : v + 6] = 0.0

    def object_qpos_slice(self, name: str) -> slice:
        a = self._object_qpos[self._check_object(name)]
        return slice(a, a + 7)

    def object_qvel_slice(self, name: str) -> slice:
        v = self._object_qvel[self._check_object(name)]
        return slice(v, v + 6)

    def _inner_joints(self, body_name: str) -> tuple[int, ...]:
        """Hinge and slide joints inside an object's body tree (a lid, a drawer): part of its state."""
        m = self.model
        root = self.body_id(body_name)
        out = []
        for j in range(m.njnt):
            kind = int(m.jnt_type[j])  # mujoco 4's enums do not compare equal to numpy integers
            if kind == int(mujoco.mjtJoint.mjJNT_FREE):
                continue
            b = int(m.jnt_bodyid[j])
            while b not in (0, root):
                b = int(m.body_parentid[b])
            if b == root:
                if kind not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                    raise ValueError(f"object {body_name!r}: only hinge and slide joints may sit inside it")
                out.append(j)
        return tuple(out)

    def object_joints(self, name: str) -> tuple[str, ...]:
        """Names of the hinge / slide joints inside an object (empty for a rigid one)."""
        m = self.model
        return tuple(
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or str(j)
            for j in self._articulations[self._check_object(name)]
        )

    def object_joint_qpos_index(self, name: str) -> np.ndarray:
        """qpos addresses of the joints inside an object, in `object_joints` order."""
        m = self.model
        return np.array([m.jnt_qposadr[j] for j in self._articulations[self._check_object(name)]], dtype=int)

    def object_state_index(self, name: str) -> np.ndarray:
        """Indices into the flat `[time, qpos, qvel]` state of everything that is this object's state: its
        free joint's pose and velocity and the position and velocity of the joints inside it."""
        m = self.model
        qp, qv = self.object_qpos_slice(name), self.object_qvel_slice(name)
        inner = self._articulations[name]
        return np.r_[
            1 + qp.start : 1 + qp.stop,
            [1 + m.jnt_qposadr[j] for j in inner],
            1 + m.nq + qv.start : 1 + m.nq + qv.stop,
            [1 + m.nq + m.jnt_dofadr[j] for j in inner],
        ].astype(np.int64)

    def set_joint_position(self, joint: str, value: float) -> None:
        """Set one hinge / slide joint and zero its velocity; call `forward()` before reading poses."""
        j = self._id(mujoco.mjtObj.mjOBJ_JOINT, joint)
        self.data.qpos[self.model.jnt_qposadr[j]] = value
        self.data.qvel[self.model.jnt_dofadr[j]] = 0.0

    def joint_position(self, joint: str) -> float:
        j = self._id(mujoco.mjtObj.mjOBJ_JOINT, joint)
        return float(self.data.qpos[self.model.jnt_qposadr[j]])

    def body_pose_matrix(self, body: str) -> np.ndarray:
        """4x4 world pose of a body (from the last forward pass)."""
        b = self.body_id(body)
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T

    def object_pose_matrix(self, name: str) -> np.ndarray:
        return self.body_pose_matrix(self.entities[self._entity_index[self._check_object(name)]].body)

    def site_pose_matrix(self, site: str) -> np.ndarray:
        s = self._id(mujoco.mjtObj.mjOBJ_SITE, site)
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[s].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[s]
        return T

    def eef_pose_matrix(self, arm: str) -> np.ndarray:
        return self.site_pose_matrix(self.arm_specs[self._check_arm(arm)].tcp_site)

    def _check_object(self, name: str) -> str:
        if name not in self._object_qpos:
            raise KeyError(f"unknown object {name!r}; objects are {list(self._object_qpos)}")
        return name

    def _check_arm(self, name: str) -> str:
        if name not in self.arm_specs:
            raise KeyError(f"unknown arm {name!r}; arms are {list(self.arm_specs)}")
        return name

    # ---- contacts ------------------------------------------------------------------------------------
    def contacts(self) -> list[Contact]:
        """Contacts of the last forward pass between different entities (the world counts as '')."""
        d, m = self.data, self.model
        out = []
        for i in range(d.ncon):
            c = d.contact[i]
            e1, e2 = self.geom_entity[c.geom1], self.geom_entity[c.geom2]
            if e1 == e2:
                continue
            out.append(
                Contact(
                    entity1=self.entities[e1].name if e1 >= 0 else "",
                    entity2=self.entities[e2].name if e2 >= 0 else "",
                    geom1=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom1) or str(c.geom1),
                    geom2=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom2) or str(c.geom2),
                    depth=float(-c.dist),
                    pos=np.array(c.pos),
                )
            )
        return out

    def contact_pairs(self) -> np.ndarray:
        """(ncon, 3) array of [entity1, entity2, depth] for fast scans (entity -1 is the world)."""
        d = self.data
        n = d.ncon
        if n == 0:
            return np.zeros((0, 3))
        geoms = d.contact.geom[:n]
        ent = self.geom_entity[geoms]
        return np.column_stack((ent, -d.contact.dist[:n]))

    def in_contact(self, a: str, b: str) -> bool:
        d = self.data
        n = d.ncon
        if n == 0:
            return False
        ia, ib = self._entity_index[a], self._entity_index[b]
        ent = self.geom_entity[d.contact.geom[:n]]
        e1, e2 = ent[:, 0], ent[:, 1]
        return bool((((e1 == ia) & (e2 == ib)) | ((e1 == ib) & (e2 == ia))).any())

    def geoms_in_contact(self, geom_a, geom_b) -> bool:
        """Whether any geom of one collection touches any of the other (last forward pass)."""
        d = self.data
        n = d.ncon
        if n == 0:
            return False
        g = d.contact.geom[:n]
        in_a, in_b = self._geom_mask(geom_a)[g], self._geom_mask(geom_b)[g]
        return bool(((in_a[:, 0] & in_b[:, 1]) | (in_b[:, 0] & in_a[:, 1])).any())

    def _geom_mask(self, geoms) -> np.ndarray:
        """Membership mask over the model's geoms (far cheaper than np.isin for a few dozen geoms), kept
        per collection: the predicates ask about the same few collections at every control step."""
        ids = geoms if isinstance(geoms, np.ndarray) else np.fromiter(geoms, dtype=np.int64)
        key = ("mask", ids.dtype.str, ids.tobytes())
        mask = self._geom_cache.get(key)
        if mask is None:
            mask = np.zeros(self.model.ngeom, dtype=bool)
            mask[ids] = True
            if len(self._geom_cache) < 4096:  # bounded, whatever collections a caller makes up
                self._geom_cache[key] = mask
        return mask

    def entity_geoms(self, name: str) -> np.ndarray:
        """Geom ids of an entity (cached: the model's structure does not change)."""
        key = ("entity", name)
        if key not in self._geom_cache:
            self._geom_cache[key] = np.flatnonzero(self.geom_entity == self._entity_index[name])
        return self._geom_cache[key]

    def body_geoms(self, body: str) -> np.ndarray:
        key = ("body", body)
        if key not in self._geom_cache:
            self._geom_cache[key] = np.flatnonzero(self.model.geom_bodyid == self.body_id(body))
        return self._geom_cache[key]

    # ---- rendering -----------------------------------------------------------------------------------
    @property
    def cameras(self) -> tuple[str, ...]:
        if self._camera_names is None:  # looked up on every render: name lookups add up
            m = self.model
            self._camera_names = tuple(
                mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)
            )
        return self._camera_names

    def renderer(self, height: int, width: int) -> mujoco.Renderer:
        key = (height, width)
        r = self._renderers.get(key)
        if r is None:
            r = mujoco.Renderer(self.model, height, width)
            self._renderers[key] = r
        return r

    def render(
        self,
        camera: str,
        height: int = 84,
        width: int = 84,
        *,
        depth: bool = False,
        segmentation: bool = False,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """RGB uint8 (H, W, 3) from a named camera; depth float32 (H, W) metres, or segmentation
        int32 (H, W, 2) [object id, object type], when asked. `out`, a C-contiguous array of that shape
        and dtype, receives the pixels instead of a new array (and is returned)."""
        if camera not in self.cameras:
            raise KeyError(f"unknown camera {camera!r}; cameras are {list(self.cameras)}")
        r = self.renderer(height, width)
        if depth:
            r.enable_depth_rendering()
        elif segmentation:
            r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=camera, scene_option=self.visual)
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
            return r.render(out=out)
        finally:
            r.disable_depth_rendering()
            r.disable_segmentation_rendering()

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    # ---- appearance ----------------------------------------------------------------------------------
    def set_entity_rgba(self, name: str, rgba) -> None:
        """Recolour every geom of an entity (materials removed so the colour shows)."""
        for g in self.entity_geoms(name):
            self.model.geom_rgba[g] = rgba
            self.model.geom_matid[g] = -1

    def set_entity_material(self, name: str, material: str) -> None:
        mat = self._id(mujoco.mjtObj.mjOBJ_MATERIAL, material)
        for g in self.entity_geoms(name):
            self.model.geom_matid[g] = mat
            self.model.geom_rgba[g] = (1, 1, 1, 1)

    def set_lighting(self, diffuse=None, ambient=None, direction_jitter=None) -> None:
        m = self.model
        if diffuse is not None:
            m.light_diffuse[:] = diffuse
        if ambient is not None:
            m.light_ambient[:] = ambient
        if direction_jitter is not None:
            d = m.light_dir + np.asarray(direction_jitter)
            m.light_dir[:] = d / np.linalg.norm(d, axis=-1, keepdims=True)
