"""The `transport` task in real MuJoCo: its expert, its two-arm action layout and the handover's contacts."""

from __future__ import annotations

import numpy as np
import pytest

import rocoda_torch  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
from rocoda_torch.sim.controller import POS_SCALE
from rocoda_torch.sim.record import record_expert
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks.transport import Transport

SEEDS = (0, 1, 2)  # attempt indices of run seed 0


@pytest.fixture(scope="module")
def env() -> TaskEnv:
    return TaskEnv(Transport())


@pytest.fixture(scope="module")
def runs(env):
    """Per seed: the expert attempt and, at every recorded state (and the final one), the contacts and
    signals that the tests below read."""
    out = {}
    for index in SEEDS:
        att = record_expert(env, 0, index)
        final = env.get_state()
        rows = []
        for state in [*att.episode.states, final]:
            env.set_state(state)
            sc = env.scene
            rows.append(
                {
                    "r0_hammer": sc.in_contact("robot0", "hammer"),
                    "r1_hammer": sc.in_contact("robot1", "hammer"),
                    "r0_cube": sc.in_contact("robot0", "cube"),
                    **env.signals(),
                }
            )
        out[index] = (att, {k: np.array([r[k] for r in rows]) for k in rows[0]})
    return out


def first_on(trace: np.ndarray) -> int:
    on = np.flatnonzero(trace)
    assert len(on), "signal never turned on"
    return int(on[0])


@pytest.mark.parametrize("index", SEEDS)
def test_expert_succeeds(runs, index):
    att, _ = runs[index]
    assert att.success, att.timed_out
    assert not att.timed_out
    assert len(att.episode) < Transport.horizon


def test_task_declares_two_arms_and_its_fixtures(env):
    task = env.task
    assert task.arms == {"robot0": "robot0_", "robot1": "robot1_"}
    assert set(task.fixtures) == {"table", "bin_front", "target_bin"}
    assert set(task.cameras) <= set(env.scene.cameras)
    assert task.signal_names() == ("grasp_hammer", "grasp_cube", "place_cube", "grasp_hammer_r1")


def test_each_half_of_the_action_drives_its_own_arm(env):
    assert env.action_dim == 14
    env.reset(np.random.default_rng(5))
    before = env.eef_poses()[:, :3, 3].copy()
    action = np.zeros(14)
    action[[6, 13]] = -1.0  # both grippers stay open
    action[7:10] = (0.4, -0.2, 0.3)
    env.step(action)
    commanded = action[7:10] * POS_SCALE
    # The controller's goal is exactly the commanded pose; the arm covers most of it in one control step.
    np.testing.assert_allclose(env.goal_poses()[1, :3, 3] - before[1], commanded, atol=1e-9)
    moved = env.eef_poses()[:, :3, 3] - before
    assert np.linalg.norm(moved[0]) < 1e-3
    cos = moved[1] @ commanded / (np.linalg.norm(moved[1]) * np.linalg.norm(commanded))
    assert cos > 0.98
    assert 0.5 < np.linalg.norm(moved[1]) / np.linalg.norm(commanded) < 1.1


@pytest.mark.parametrize("index", SEEDS)
def test_arms_keep_to_their_own_objects_until_the_handover(runs, index):
    _, tr = runs[index]
    assert not tr["r0_cube"].any()
    # robot1 first touches the hammer only after robot0 has lifted it and robot1 has placed the cube.
    first_r1_touch = first_on(tr["r1_hammer"])
    assert first_r1_touch > max(first_on(tr["grasp_hammer"]), first_on(tr["place_cube"]))
    # At the handover both arms hold the hammer at once, then robot0 lets go of it for good.
    both = tr["r0_hammer"] & tr["r1_hammer"]
    assert both.any()
    last_both = int(np.flatnonzero(both)[-1])
    assert not tr["r0_hammer"][last_both + 1 :].any()


@pytest.mark.parametrize("index", SEEDS)
def test_signals_turn_on_in_task_order(runs, index):
    _, tr = runs[index]
    r1_grasp = first_on(tr["grasp_hammer_r1"])
    assert first_on(tr["grasp_hammer"]) < r1_grasp
    assert first_on(tr["grasp_cube"]) < first_on(tr["place_cube"]) < r1_grasp
    assert r1_grasp <= first_on(tr["handover_done"]) < first_on(tr["place_hammer"])
    assert tr["place_hammer"][-1] and tr["place_cube"][-1]
