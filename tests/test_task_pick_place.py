"""The `pick_place` task on real MuJoCo: layout, variants, signals, textures and its scripted expert."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import rocoda_torch  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
from rocoda_torch.sim.mjcf import TABLE_TOP
from rocoda_torch.sim.record import episode_rng, record_expert
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks.pick_place import (
    BASKET_INNER_HALF,
    BASKET_POS,
    BASKET_WALL,
    BY_NAME,
    DISTRACTORS,
    TARGET,
    PickPlace,
    park_pose,
)

TABLE_HALF = 0.4


@pytest.fixture(scope="module")
def env5() -> TaskEnv:
    return TaskEnv(PickPlace(num_distractors=5))


@pytest.fixture(scope="module")
def env2() -> TaskEnv:
    return TaskEnv(PickPlace(num_distractors=2))


@pytest.fixture(scope="module")
def demo2(env2):
    attempt = record_expert(env2, 0, 0)
    assert attempt.success
    return attempt.episode


@pytest.mark.parametrize(("seed", "index"), [(0, 0), (0, 1), (3, 7), (11, 2)])
def test_expert_succeeds_with_five_distractors(env5, seed, index):
    attempt = record_expert(env5, seed, index)
    assert attempt.success, f"expert failed on ({seed}, {index}): timed out {attempt.timed_out}"
    assert not attempt.timed_out
    assert len(attempt.episode) < env5.task.horizon


def test_entities_cameras_and_subtasks(env5):
    scene = env5.scene
    assert scene.entity_names == ("robot0", TARGET, *DISTRACTORS, "table", "basket")
    assert set(scene.cameras) == {"agentview", "robot0_eye_in_hand"}
    assert env5.task.signal_names() == ("grasp",)
    assert env5.task.subtasks[-1].target == "basket"


def test_initial_states_keep_objects_apart_and_on_the_table(env5):
    outer = BASKET_INNER_HALF + 2 * BASKET_WALL
    for index in range(6):
        env5.reset(episode_rng(5, index))
        active = (TARGET, *DISTRACTORS)
        poses = {n: env5.scene.object_pose(n) for n in active}
        for name, (pos, quat) in poses.items():
            g = BY_NAME[name]
            assert np.all(np.abs(pos[:2]) < TABLE_HALF - g.footprint), name
            assert abs(pos[2] - (TABLE_TOP + g.half_height)) < 2e-3, f"{name} is not resting on the table"
            assert abs(quat[1]) < 1e-2 and abs(quat[2]) < 1e-2, f"{name} is not upright"
            # Footprint circle clear of the basket's outer square.
            gap = np.abs(pos[:2] - np.array(BASKET_POS)) - outer
            assert np.max(gap) > g.footprint, f"{name} overlaps the basket"
        for a, b in itertools.combinations(active, 2):
            gap = np.linalg.norm(poses[a][0][:2] - poses[b][0][:2])
            assert gap > BY_NAME[a].footprint + BY_NAME[b].footprint, (a, b)
        assert not any(env5.signals().values()) and not env5.success()


def test_state_size_is_the_same_for_every_variant():
    envs = {k: TaskEnv(PickPlace(num_distractors=k)) for k in (0, 2, 5)}
    sizes = {k: e.scene.state_size for k, e in envs.items()}
    assert len(set(sizes.values())) == 1, sizes
    # A state from one variant can be set in another.
    state = envs[5].reset(episode_rng(0, 0))
    envs[0].set_state(state)
    assert np.array_equal(envs[0].get_state(), state)


def test_parked_distractors_stay_parked(env2, demo2):
    parked = DISTRACTORS[2:]
    poses = demo2.datagen.object_poses
    for name in parked:
        home, _ = park_pose(name)
        track = poses[name][:, :3, 3]
        assert np.all(np.abs(track[:, :2] - home[:2]) < 1e-3), name
        assert np.all(np.abs(track[:, 2] - home[2]) < 2e-3), name
    homes = np.array([park_pose(n)[0] for n in parked])
    assert len(np.unique(homes.round(3), axis=0)) == len(parked)
    assert np.all(homes[:, 0] > 1.0), "parked objects must be off the table, behind the agentview camera"


def test_grasp_turns_on_before_place_and_place_only_at_the_end(env2, demo2):
    grasp = demo2.datagen.subtask_term_signals["grasp"].astype(bool)
    env2.set_state(demo2.states[0])
    place = []
    for state in demo2.states:
        env2.set_state(state)
        place.append(env2.signals()["place"])
    place = np.array(place)
    assert grasp.any() and place.any()
    first_place = int(np.argmax(place))
    assert np.argmax(grasp) < first_place
    assert place[first_place:].all(), "place must stay on once it is on"
    assert len(place) - first_place <= 6, "place turns on only as the demo ends"
    assert not grasp[first_place:].any(), "the gripper has let go when the target is placed"


def test_texture_changes_the_image_but_not_the_physics(env2, demo2):
    textured = TaskEnv(PickPlace(num_distractors=2, texture="checker"))
    plain = env2
    for e in (plain, textured):
        e.set_state(demo2.states[0])
    assert not np.array_equal(plain.render("agentview", 64, 64), textured.render("agentview", 64, 64))
    for a in demo2.actions[:40]:
        plain.step(a)
        textured.step(a)
    assert np.array_equal(plain.get_state(), textured.get_state())


def test_invalid_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match=r"num_distractors must be an int in 0\.\.5, got 6"):
        PickPlace(num_distractors=6)
    with pytest.raises(ValueError, match=r"num_distractors must be an int in 0\.\.5, got -1"):
        PickPlace(num_distractors=-1)
    with pytest.raises(ValueError, match=r"num_distractors must be an int"):
        PickPlace(num_distractors=True)
    assert PickPlace(num_distractors=np.int64(3)).active_distractors == DISTRACTORS[:3]
    with pytest.raises(ValueError, match=r"unknown texture 'marble'; known textures are \[.*'checker'"):
        PickPlace(texture="marble")
