"""pytorch-kinematics model of the arm against MuJoCo, and batched IK."""

from __future__ import annotations

import numpy as np
import pytest

import rocoda_torch  # noqa: F401
from rocoda_torch.sim.kinematics import ArmKinematics
from rocoda_torch.sim.panda import JOINT_LIMITS, READY_Q
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task

LO, HI = np.array(JOINT_LIMITS).T


@pytest.fixture(scope="module")
def env():
    return TaskEnv(make_task("transport"))


@pytest.mark.parametrize("arm", ["robot0", "robot1"])
def test_fk_matches_mujoco_site_in_world(env, arm):
    scene, ctrl = env.scene, env.controllers[arm]
    kin = ArmKinematics(scene.model, scene.arm_specs[arm])
    rng = np.random.default_rng(0)
    qs = rng.uniform(0.9 * LO, 0.9 * HI, size=(10, 7))
    fk = kin.fk(qs)
    for q, T in zip(qs, fk, strict=True):
        scene.data.qpos[ctrl.qpos_idx] = q
        scene.forward()
        assert np.allclose(T, ctrl.eef_pose(), atol=1e-6)


def _panda_kinematics():
    env = TaskEnv(make_task("stack_three"))
    return ArmKinematics(env.scene.model, env.scene.arm_specs["robot0"])


def test_ik_reaches_reachable_goals_and_is_seeded():
    kin = _panda_kinematics()
    rng = np.random.default_rng(1)
    qs = rng.uniform(0.8 * LO, 0.8 * HI, size=(64, 7))
    goals = kin.fk(qs)
    res = kin.ik(goals, np.random.default_rng(5))
    assert res.converged.mean() >= 0.95
    ok = res.converged
    assert np.allclose(kin.fk(res.q[ok]), goals[ok], atol=2e-3)
    assert np.all(res.q >= LO - 1e-9) and np.all(res.q <= HI + 1e-9)
    again = kin.ik(goals, np.random.default_rng(5))
    assert np.array_equal(again.q, res.q)


def test_ik_along_a_path_stays_on_one_branch():
    kin = _panda_kinematics()
    q_path = np.array(READY_Q) + np.linspace(0, 1, 30)[:, None] * np.array(
        [0.4, 0.2, -0.3, 0.3, 0.2, -0.2, 0.5]
    )
    goals = kin.fk(q_path)
    res = kin.ik(goals, np.random.default_rng(0), initial=np.vstack((q_path[:1], q_path[:-1])))
    assert res.converged.all()
    assert np.abs(np.diff(res.q, axis=0)).max() < 0.1  # no jumps between consecutive solutions
