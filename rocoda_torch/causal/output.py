"""A counterfactual as an `Episode`: source actions and arm annotations, the new states, and the object
poses and low-dimensional observations recomputed from them (camera frames are rendered later)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..episodes import DatagenInfo, Episode, Provenance
from ..sim.env import ControlledEnv
from .phases import PhaseTable
from .resample import Counterfactual

SEGMENT_KEY = "rocoda_segment"
# Per step, the last step an item's action chunk may reach (episodes drawn with a lead; see
# `Counterfactual.reach`): the Dataset pads a chunk there rather than at the next cut.
REACH_KEY = "rocoda_action_reach"


def counterfactual_episode(
    source: Episode,
    cf: Counterfactual,
    env: ControlledEnv,
    phases: PhaseTable,
    *,
    name: str,
    augmentation: str,
    params: dict,
    seed: int,
) -> Episode:
    states = cf.states
    # Only object entries differ from the source (the arms are bit-identical), so the arm observations are
    # the source's and the object ones are recomputed from the new states; recorded keys the simulator
    # cannot recompute are left out rather than kept stale.
    stale = set(env.stale_obs_keys())
    obs = {k: np.asarray(v) for k, v in source.obs.items() if np.ndim(v) < 3 and k not in stale}
    if cf.gripper:  # finger openings changed too: every key the simulator gives is recomputed
        dg = source.datagen
        eef = None if dg is None or dg.eef_pose is None else np.asarray(dg.eef_pose)
        if eef is not None and eef.ndim == 3:
            eef = eef[:, None]
        if eef is None:  # the arm joints are the source's: the end effector's poses follow from them
            eef = np.stack([_eef_at(env, state) for state in states])
        obs.update(
            {k: v for k, v in env.observations_of(states, eef).items() if k in obs or k not in source.obs}
        )
    else:
        obs.update(env.object_observations_of(states))
    objects = env.object_poses_of(states)
    dg = source.datagen
    datagen = DatagenInfo(
        eef_pose=None if dg is None else dg.eef_pose,
        target_pose=None if dg is None else dg.target_pose,
        object_poses=objects,
        gripper_action=None if dg is None else dg.gripper_action,
        subtask_term_signals={} if dg is None else dict(dg.subtask_term_signals),
    )
    record = {
        **params,
        "assignments": [dataclasses.asdict(a) for a in cf.assignments],
        "gripper_assignments": [dataclasses.asdict(a) for a in cf.gripper],
        "kept_from_source": [list(p) for p in cf.kept],
    }
    return Episode(
        name=name,
        states=states,
        actions=source.actions,
        rewards=source.rewards,
        dones=source.dones,
        obs=obs,
        datagen=datagen,
        phases={arm: phases.phases[source.name][arm].labels() for arm in phases.arms},
        # Where objects stop following one recorded motion (see Counterfactual.segments): other tools read
        # it as demo/<SEGMENT_KEY>; the Dataset never serves a window across a change of it.
        extras={SEGMENT_KEY: cf.segments(), **({} if cf.reach is None else {REACH_KEY: cf.reach})},
        attrs={k: v for k, v in source.attrs.items() if k == "model_file"},
        provenance=Provenance(
            source_file=source.provenance.source_file,
            source_demo=source.name,
            augmentation=augmentation,
            params=record,
            seed=seed,
        ),
    )


def _eef_at(env: ControlledEnv, state: np.ndarray) -> np.ndarray:
    env.scene.set_pose_state(state)
    return env.eef_poses()
