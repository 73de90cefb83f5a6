"""The finger gap and an object's width across it, read from the geometry: a hand holding a cube in MuJoCo
measures the cube's width (its MJCF size), not its summed joint opening; a cube turned about z is as wide
as its turned square; an arm without finger bodies is refused by name."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from rocoda_torch.sim.aperture import FingerGap, extent_along
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.sim.scene import Scene
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task


def cube_width(env: TaskEnv, name: str) -> float:
    (geom,) = env.scene.entity_geoms(name)
    assert env.scene.model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_BOX
    return 2.0 * float(env.scene.model.geom_size[geom][0])


def test_a_hand_holding_the_cube_measures_the_cube_not_its_joint_opening():
    (demo,), _ = collect_expert_demos("stack_three", 1, seed=0, cameras=())
    env = TaskEnv(make_task("stack_three"))
    env.start_episode(np.asarray(demo.states[0]))
    gap = FingerGap(env.scene, "robot0")
    assert gap.width() > 0.08  # the expert starts fully open
    held = 0
    for action in np.asarray(demo.actions):
        env.step(action)
        held = held + 1 if env.signals()["grasp_green"] else 0
        if held == 5:  # settled around the cube
            break
    assert held == 5
    width = cube_width(env, "cube_green")
    assert width == pytest.approx(0.042)
    assert gap.width() == pytest.approx(width, abs=0.0015)  # the pads touch its faces
    summed = float(env.controllers["robot0"].finger_positions().sum())
    assert summed < width - 0.008  # the joints read 12 mm less: the pads stand apart at joint zero
    # Across the fingers the cube is as wide as its face: the expert turns the hand square to it.
    assert extent_along(env.scene, "cube_green", gap.axis()) == pytest.approx(width, abs=0.002)


def test_the_gap_follows_prismatic_fingers_one_for_one_and_the_axis_is_the_hands_y():
    env = TaskEnv(make_task("stack_three"))
    env.reset(np.random.default_rng(3))
    gap = FingerGap(env.scene, "robot0")
    idx = env.controllers["robot0"].finger_qpos_idx
    widths = []
    for q in (0.035, 0.025, 0.015, 0.005):
        env.scene.data.qpos[idx] = q
        env.scene.forward()
        widths.append(gap.width())
    assert np.diff(widths) == pytest.approx([-0.02] * 3, abs=1e-9)  # two fingers, 10 mm each
    hand_y = env.scene.eef_pose_matrix("robot0")[:3, 1]
    assert abs(float(gap.axis() @ hand_y)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("yaw_deg", [0.0, 20.0, 45.0, 90.0])
def test_a_turned_cube_is_as_wide_as_its_turned_square(yaw_deg):
    env = TaskEnv(make_task("stack_three"))
    env.reset(np.random.default_rng(0))
    scene, width = env.scene, cube_width(env, "cube_red")
    yaw = np.radians(yaw_deg)
    pos, _ = scene.object_pose("cube_red")
    scene.set_object_pose("cube_red", pos, [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    scene.forward()
    expected = width * (abs(np.cos(yaw)) + abs(np.sin(yaw)))
    assert extent_along(scene, "cube_red", [1.0, 0.0, 0.0]) == pytest.approx(expected, abs=1e-9)
    assert extent_along(scene, "cube_red", [0.0, 0.0, 2.0]) == pytest.approx(width, abs=1e-9)


def test_an_arm_without_finger_bodies_is_refused_by_name():
    env = TaskEnv(make_task("stack_three"))
    spec = dataclasses.replace(env.scene.arm_specs["robot0"], finger_bodies=())
    scene = Scene(env.scene.model, arms={"robot0": spec}, objects=env.task.objects)
    with pytest.raises(ValueError, match=r"arm 'robot0': measuring the finger gap needs two or more"):
        FingerGap(scene, "robot0")
