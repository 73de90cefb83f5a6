"""The `coffee` task on real MuJoCo: an articulated machine (a hinged lid), its expert, its causal phases,
and the lid's angle travelling with the machine through CausalResample and SE3Retarget.

Success is judged here from the raw state (qpos read by address, poses rebuilt with numpy), not by the
task's own predicates."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from raw_state import free_joint_address, rotation_wxyz

import rocoda_torch  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
from rocoda_torch.sim.record import collect_expert_demos, episode_rng, record_expert
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.sim.tasks.coffee import HOLDER_FLOOR, HOLDER_INNER, HOLDER_X, LID_JOINT, LID_OPEN, POD_HALF
from rocoda_torch.transforms import CausalResample, SE3Retarget

P = frozenset


def _addresses(model):
    lid = int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, LID_JOINT)])
    return free_joint_address(model, "coffee_pod"), free_joint_address(model, "coffee_machine"), lid


def brewed(model, state) -> bool:
    """Pod upright in the holder's cup on its floor, lid shut: from qpos alone."""
    pod, machine, lid = _addresses(model)
    qpos = state[1 : 1 + model.nq]
    R = rotation_wxyz(qpos[machine + 3 : machine + 7])
    rel = R.T @ (qpos[pod : pod + 3] - qpos[machine : machine + 3])
    in_cup = abs(rel[0] - HOLDER_X) < HOLDER_INNER and abs(rel[1]) < HOLDER_INNER
    on_floor = abs(rel[2] - (HOLDER_FLOOR + POD_HALF)) < 0.006
    upright = rotation_wxyz(qpos[pod + 3 : pod + 7])[2, 2] > 0.97
    return bool(in_cup and on_floor and upright and qpos[lid] < 0.1)


@pytest.fixture(scope="module")
def env() -> TaskEnv:
    return TaskEnv(make_task("coffee"))


@pytest.fixture(scope="module")
def demos():
    demos, _ = collect_expert_demos("coffee", 6, seed=1, cameras=())
    return demos


@pytest.mark.parametrize(("seed", "index"), [(0, 0), (0, 1), (4, 9)])
def test_expert_brews(env, seed, index):
    attempt = record_expert(env, seed, index)
    assert attempt.success, f"expert failed on ({seed}, {index})"
    states = attempt.episode.states
    assert not brewed(env.model, states[0]) and brewed(env.model, states[-1])
    signals = attempt.episode.datagen.subtask_term_signals
    first = {k: int(np.argmax(v)) for k, v in signals.items()}
    assert first["grasp"] < first["insert"] < first["lid_closed"]


def test_the_lid_starts_open_on_its_limit_and_is_part_of_the_machine(env):
    env.reset(episode_rng(2, 0))
    scene = env.scene
    assert abs(scene.joint_position(LID_JOINT) - LID_OPEN) < 0.02
    assert scene.object_joints("coffee_machine") == (LID_JOINT,)
    assert scene.object_joints("coffee_pod") == ()
    _, _, lid = _addresses(env.model)
    index = scene.object_state_index("coffee_machine")
    assert 1 + lid in index and len(index) == 7 + 1 + 6 + 1
    # The low-dim observation carries the lid's angle after the machine's pose.
    obs = env.observe()["object"]
    assert obs.shape == (7 + 8,) and abs(obs[-1] - scene.joint_position(LID_JOINT)) < 1e-12
    # The machine stands still where it was put, lid and all.
    before = env.scene.get_state()
    for _ in range(20):
        env.step(np.r_[np.zeros(6), -1.0])
    assert np.allclose(env.scene.get_state()[1 + lid], before[1 + lid], atol=1e-3)


def test_phases_and_partitions(demos):
    cr = CausalResample(num_per_episode=2).prepare(demos)
    assert cr.phase_table.counts == {"robot0": 4}
    g = cr.graphs
    expected = {
        0: {P({"coffee_machine"})},  # reaching for the pod: the machine does not matter
        1: set(),  # carrying the pod into the holder
        2: {P({"coffee_machine", "coffee_pod"})},  # pod in, hand going to the lid: they move as one
        3: set(),  # pushing the lid shut
    }
    for k, parts in expected.items():
        assert set(g.resampleable([(k,)])) == parts, k


def test_resampled_machine_brings_its_own_lid_angle(env, demos):
    cr = CausalResample(num_per_episode=2).prepare(demos)
    out, _ = cr.generate(demos, seed=3)
    assert len(out) > 0
    _, machine, lid = _addresses(env.model)
    # Every (machine pose, lid angle) pair of every counterfactual state is one recorded pair of a source.
    recorded = np.concatenate([ep.states[:, [1 + machine, 1 + machine + 1, 1 + lid]] for ep in demos])
    moved = 0
    for ep in out:
        pairs = ep.states[:, [1 + machine, 1 + machine + 1, 1 + lid]]
        d = np.abs(pairs[:, None, :] - recorded[None, :, :]).max(axis=-1).min(axis=1)
        assert d.max() < 1e-9
        src = demos[ep.provenance.source_demo].states
        moved += int(np.any(np.abs(ep.states[:, 1 + machine] - src[: len(ep), 1 + machine]) > 1e-6))
    assert moved > 0, "no counterfactual took the machine from another demo"


def test_se3_retarget_moves_the_lid_push_with_the_machine(env, demos):
    out, _ = SE3Retarget(2, max_attempts=60).generate(demos, seed=0)
    assert len(out) == 2
    for ep in out:
        assert brewed(env.model, ep.states[-1])
        _, machine, _ = _addresses(env.model)
        starts = [d.states[0, 1 + machine : 1 + machine + 2] for d in demos]
        gap = min(np.linalg.norm(ep.states[0, 1 + machine : 1 + machine + 2] - s) for s in starts)
        assert gap > 1e-4, "the generated scene repeats a source's machine placement"
