"""The two-arm tasks in real MuJoCo: `transport` (the paper's: a lidded start bin, a back bin) and
`transport_handover` (without them): their experts, the two-arm action layout, the handover's contacts,
and, for `transport`, the lid coming off before the hammer comes out (judged from the raw state)."""

from __future__ import annotations

import numpy as np
import pytest

import rocoda_torch  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
from rocoda_torch.sim.controller import POS_SCALE
from rocoda_torch.sim.mjcf import TABLE_TOP
from rocoda_torch.sim.record import record_expert
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.sim.tasks.transport import START_CENTRE, START_HEIGHT, START_INNER
from rocoda_torch.sim.tasks.transport_handover import BINS

SEEDS = (0, 1, 2)  # attempt indices of run seed 0


@pytest.fixture(scope="module", params=["transport", "transport_handover"])
def env(request) -> TaskEnv:
    return TaskEnv(make_task(request.param))


@pytest.fixture(scope="module")
def runs(env):
    return record_runs(env)


@pytest.fixture(scope="module")
def paper_env() -> TaskEnv:
    return TaskEnv(make_task("transport"))


@pytest.fixture(scope="module")
def paper_runs(paper_env):
    return record_runs(paper_env)


def record_runs(env):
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
    out["horizon"] = env.task.horizon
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
    assert len(att.episode) < env_horizon(runs)


def env_horizon(runs) -> int:
    return runs["horizon"]


def test_task_declares_two_arms_and_its_fixtures(env):
    task = env.task
    assert task.arms == {"robot0": "robot0_", "robot1": "robot1_"}
    assert set(task.cameras) <= set(env.scene.cameras)
    if task.name == "transport":
        assert set(task.fixtures) == {"table", "start_bin", "bin_back", "bin_front", "target_bin"}
        assert task.signal_names() == (
            "grasp_lid",
            "lid_off",
            "grasp_hammer",
            "grasp_cube",
            "place_cube",
            "grasp_hammer_r1",
        )
    else:
        assert set(task.fixtures) == {"table", "bin_front", "target_bin"}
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


def _qpos_position(env, state, body):
    m = env.model
    j = m.body_jntadr[m.body(body).id]
    a = int(m.jnt_qposadr[j])
    return state[1 + a : 1 + a + 3]


@pytest.mark.parametrize("index", SEEDS)
def test_paper_transport_lid_comes_off_first_and_everything_ends_in_its_bin(paper_env, paper_runs, index):
    env = paper_env
    att, tr = paper_runs[index]
    states = att.episode.states
    lid = np.array([_qpos_position(env, s, "lid") for s in states])
    hammer = np.array([_qpos_position(env, s, "hammer") for s in states])
    # The lid starts on the start bin's walls, over the hammer.
    assert abs(lid[0, 2] - (TABLE_TOP + START_HEIGHT)) < 0.01
    assert np.all(np.abs(hammer[0, :2] - START_CENTRE) < START_INNER)
    # The hammer rises above the bin's walls only after the lid has come off and lies on the table.
    lid_down = np.flatnonzero(
        (np.abs(lid[:, 1] - START_CENTRE[1]) > START_INNER[1]) & (lid[:, 2] < TABLE_TOP + 0.02)
    )
    hammer_out = np.flatnonzero(hammer[:, 2] > TABLE_TOP + START_HEIGHT + 0.02)
    assert len(lid_down) and len(hammer_out) and lid_down[0] < hammer_out[0]
    assert first_on(tr["lid_off"]) < first_on(tr["grasp_hammer"])
    # At the end: the cube in bin_front, the hammer in target_bin (centres within the inner walls).
    cube = _qpos_position(env, states[-1], "cube")
    for pos, name in ((cube, "bin_front"), (hammer[-1], "target_bin")):
        (cx, cy), (ix, iy) = BINS[name]
        assert abs(pos[0] - cx) < ix and abs(pos[1] - cy) < iy, name
