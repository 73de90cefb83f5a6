"""Scene, controller and stack_three on real MuJoCo models."""

from __future__ import annotations

import math

import numpy as np
import pytest

import rocoda_torch  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
from rocoda_torch.sim.expert import top_down
from rocoda_torch.sim.mjcf import TABLE_TOP
from rocoda_torch.sim.record import episode_rng, record_expert, replay_actions
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.sim.tasks.stack_three import HALF


@pytest.fixture(scope="module")
def env() -> TaskEnv:
    return TaskEnv(make_task("stack_three"))


@pytest.fixture(scope="module")
def demo(env):
    attempt = record_expert(env, seed=7, index=0)
    assert attempt.success
    return attempt.episode


def test_entities_and_state_layout(env):
    scene = env.scene
    assert scene.entity_names == ("robot0", "cube_red", "cube_green", "cube_blue", "table")
    assert [e.kind for e in scene.entities] == ["arm", "object", "object", "object", "fixture"]
    assert scene.state_size == 1 + env.model.nq + env.model.nv
    assert set(scene.cameras) == {"agentview", "robot0_eye_in_hand"}


def test_set_get_state_round_trip_is_exact(env, demo):
    for state in demo.states[[0, len(demo) // 2, -1]]:
        env.scene.set_state(state)
        assert np.array_equal(env.scene.get_state(), state)


def test_set_state_rejects_wrong_size(env):
    with pytest.raises(ValueError, match=r"state must have shape"):
        env.scene.set_state(np.zeros(3))


def test_object_pose_round_trip_is_exact(env):
    env.reset(episode_rng(0, 0))
    pos = np.array([0.031, -0.052, TABLE_TOP + HALF])
    yaw = 0.7
    quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    env.scene.set_object_pose("cube_green", pos, quat)
    got_pos, got_quat = env.scene.object_pose("cube_green")
    assert np.array_equal(got_pos, pos) and np.array_equal(got_quat, quat)
    env.scene.forward()
    T = env.scene.object_pose_matrix("cube_green")
    assert np.allclose(T[:3, 3], pos) and np.isclose(math.atan2(T[1, 0], T[0, 0]), yaw)


def test_set_object_pose_rejects_non_unit_quaternion(env):
    with pytest.raises(ValueError, match="must be unit"):
        env.scene.set_object_pose("cube_red", [0, 0, 1], [1, 1, 0, 0])
    with pytest.raises(KeyError, match="unknown object 'nope'"):
        env.scene.object_pose("nope")


def test_replay_reproduces_states_bit_for_bit(env, demo):
    states = replay_actions(env, demo.states[0], demo.actions)
    assert np.array_equal(states, demo.states)


def test_contacts_report_penetration_and_resting(env):
    env.reset(episode_rng(0, 1))
    scene = env.scene
    down = np.array([1.0, 0, 0, 0])
    # Red and green overlap by 5 mm along x; blue rests alone on the table.
    scene.set_object_pose("cube_red", [0.0, 0.0, TABLE_TOP + HALF], down)
    scene.set_object_pose("cube_green", [2 * HALF - 0.005, 0.0, TABLE_TOP + HALF], down)
    scene.set_object_pose("cube_blue", [0.0, 0.15, TABLE_TOP + HALF], down)
    scene.forward()
    contacts = scene.contacts()
    pair = [c for c in contacts if {c.entity1, c.entity2} == {"cube_red", "cube_green"}]
    assert pair, "interpenetrating cubes must be reported"
    assert max(c.depth for c in pair) == pytest.approx(0.005, abs=5e-4)
    blue = [c for c in contacts if "cube_blue" in (c.entity1, c.entity2)]
    assert blue and {frozenset((c.entity1, c.entity2)) for c in blue} == {frozenset(("cube_blue", "table"))}
    assert max(c.depth for c in blue) < 1e-3  # resting, not sunk into the table
    assert scene.in_contact("cube_red", "cube_green") and not scene.in_contact("cube_blue", "cube_red")


def test_delta_action_moves_end_effector_by_commanded_amount(env):
    env.reset(episode_rng(0, 2))
    ctrl = env.controllers["robot0"]
    start = ctrl.eef_pose()
    action = np.array([0.5, -0.4, -0.6, 0.0, 0.0, 0.0, -1.0])  # 2.5 cm, -2 cm, -3 cm
    env.step(action)
    for _ in range(5):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    moved = ctrl.eef_pose()[:3, 3] - start[:3, 3]
    commanded = np.array([0.025, -0.02, -0.03])
    # Like robosuite's OSC, the next action is relative to where the arm is, so a lagging arm keeps
    # most but not all of a one-step delta: the same direction, 60-100 % of the length.
    cosine = moved @ commanded / (np.linalg.norm(moved) * np.linalg.norm(commanded))
    assert cosine > 0.99
    assert 0.6 < np.linalg.norm(moved) / np.linalg.norm(commanded) < 1.0


def test_rotation_delta_and_gripper(env):
    env.reset(episode_rng(0, 3))
    ctrl = env.controllers["robot0"]
    start = ctrl.eef_pose()
    env.step(np.array([0, 0, 0, 0, 0, 0.4, 1.0]))  # 0.2 rad about world z, close
    for _ in range(10):
        env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    R = ctrl.eef_pose()[:3, :3] @ start[:3, :3].T
    assert 0.6 * 0.2 < math.atan2(R[1, 0], R[0, 0]) <= 0.2  # most of the commanded yaw, as for position
    assert abs(R[2, 2] - 1.0) < 1e-3  # and about z only
    assert np.all(ctrl.finger_positions() < 0.002)
    for _ in range(10):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert np.all(ctrl.finger_positions() > 0.038)


def test_absolute_pose_and_joint_control():
    env = TaskEnv(make_task("stack_three"), action_kind="abs_eef")
    env.reset(episode_rng(0, 4))
    goal = top_down((0.05, 0.1, TABLE_TOP + 0.15), 0.3)
    rotvec = np.array([0.0, 0.0, 0.0])
    from rocoda_torch.sim.controller import axis_angle_between

    rotvec = axis_angle_between(np.eye(3), goal[:3, :3])
    for _ in range(40):
        env.step(np.concatenate((goal[:3, 3], rotvec, [-1.0])))
    T = env.controllers["robot0"].eef_pose()
    assert np.linalg.norm(T[:3, 3] - goal[:3, 3]) < 0.005
    assert np.linalg.norm(axis_angle_between(T[:3, :3], goal[:3, :3])) < 0.02

    jenv = TaskEnv(make_task("stack_three"), action_kind="joint")
    jenv.reset(episode_rng(0, 4))
    q_goal = jenv.controllers["robot0"].solve_ik(goal, jenv.controllers["robot0"].joint_positions())
    for _ in range(30):
        jenv.step(np.concatenate((q_goal, [-1.0])))
    assert np.allclose(jenv.controllers["robot0"].joint_positions(), q_goal, atol=0.01)
    assert np.linalg.norm(jenv.controllers["robot0"].eef_pose()[:3, 3] - goal[:3, 3]) < 0.01


def test_action_shape_and_values_checked(env):
    with pytest.raises(ValueError, match=r"action must have shape \(7,\)"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(7, np.nan))


def test_render_rgb_depth_segmentation(env):
    env.reset(episode_rng(0, 5))
    rgb = env.scene.render("agentview", 84, 96)
    assert rgb.shape == (84, 96, 3) and rgb.dtype == np.uint8 and rgb.std() > 5
    depth = env.scene.render("agentview", 64, 64, depth=True)
    assert depth.shape == (64, 64) and depth.dtype == np.float32
    assert 0.3 < float(np.median(depth)) < 3.0  # metres from the camera to the table
    seg = env.scene.render("robot0_eye_in_hand", 32, 32, segmentation=True)
    assert seg.shape == (32, 32, 2)
    # After depth/segmentation the renderer is back to colour.
    assert np.array_equal(env.scene.render("agentview", 84, 96), rgb)
    with pytest.raises(KeyError, match="unknown camera"):
        env.scene.render("nope")


def test_recolouring_changes_pixels_not_physics(env):
    state = env.reset(episode_rng(0, 6))
    before = env.scene.render("agentview", 64, 64)
    original = env.model.geom_rgba.copy(), env.model.geom_matid.copy()
    try:
        env.scene.set_entity_rgba("cube_red", (1.0, 1.0, 0.0, 1.0))
        after = env.scene.render("agentview", 64, 64)
        assert np.abs(after.astype(int) - before.astype(int)).sum() > 0
        assert np.array_equal(env.get_state(), state)
    finally:
        env.model.geom_rgba[:], env.model.geom_matid[:] = original


def test_expert_succeeds_and_signals_come_in_order(env):
    for index in range(3):
        attempt = record_expert(env, seed=11, index=index)
        assert attempt.success, f"seed (11, {index}) failed: {attempt.timed_out}"
        sig = attempt.episode.datagen.subtask_term_signals
        first = {k: int(np.argmax(v)) if v.any() else None for k, v in sig.items()}
        assert None not in first.values()
        assert first["grasp_green"] < first["stack_green"] < first["grasp_blue"] < first["stack_blue"]


def test_initial_states_depend_only_on_seed_and_index(env):
    a = env.reset(episode_rng(3, 9))
    env.reset(episode_rng(3, 10))
    b = env.reset(episode_rng(3, 9))
    assert np.array_equal(a, b)
    for name in ("cube_red", "cube_green", "cube_blue"):
        pos, _ = env.scene.object_pose(name)
        assert abs(pos[2] - (TABLE_TOP + HALF)) < 2e-3


@pytest.mark.parametrize("name", ["stack_three", "pick_place", "transport"])
def test_success_signals_agree_with_the_success_check(name):
    """Loops that read success from the signals must see what task.success sees, at every step."""
    env = TaskEnv(make_task(name))
    attempt = record_expert(env, seed=4, index=0)
    assert attempt.success
    final = env.get_state()
    checked = [*attempt.episode.states[:: max(1, len(attempt.episode) // 40)], final]
    for state in checked:
        env.set_state(state)
        signals = env.signals()
        assert all(signals[s] for s in env.task.success_signals) == env.success()


def test_pose_only_state_renders_like_a_full_set_state(env, demo):
    state = demo.states[len(demo) // 3]
    env.scene.set_state(state)
    full = env.scene.render("agentview", 48, 48)
    env.reset(episode_rng(0, 7))
    env.scene.set_pose_state(state)
    assert np.array_equal(env.scene.render("agentview", 48, 48), full)
