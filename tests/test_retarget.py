"""SE3Retarget: equivariance of the geometry, identity retargeting, action spaces, replays, two arms."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from rocoda_torch.geometry import invert
from rocoda_torch.io.robomimic import read_robomimic, write_robomimic
from rocoda_torch.retarget.poses import CUBE, interpolate, pose_distance, symmetric_transform, transform_path
from rocoda_torch.retarget.sources import load_sources
from rocoda_torch.sim.expert import top_down
from rocoda_torch.sim.record import collect_expert_demos, replay_actions
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.transforms.se3_retarget import GenerationReport, SE3Retarget


def random_pose(rng) -> np.ndarray:
    from rocoda_torch.geometry import axis_angle_to_matrix

    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(rng.normal(size=3))
    T[:3, 3] = rng.normal(size=3)
    return T


@pytest.fixture(scope="module")
def stack():
    demos, _ = collect_expert_demos("stack_three", 10, seed=0, cameras=())
    return demos


# ---- geometry ---------------------------------------------------------------------------------------
def test_transform_then_inverse_returns_the_segment():
    rng = np.random.default_rng(0)
    path = np.stack([random_pose(rng) for _ in range(20)])
    T = random_pose(rng)
    back = transform_path(invert(T), transform_path(T, path))
    assert np.allclose(back, path, atol=1e-12)
    # The path keeps its relation to the moved object: T_obj_new^-1 (T path) == T_obj_src^-1 path.
    obj_src = random_pose(rng)
    obj_new = T @ obj_src
    assert np.allclose(np.linalg.solve(obj_new, transform_path(T, path)), np.linalg.solve(obj_src, path))


def test_symmetry_picks_the_least_rotation():
    src = top_down((0.0, 0.0, 0.8), 0.0)
    src[:3, :3] = np.eye(3)
    new = src.copy()
    c, s = math.cos(math.radians(80)), math.sin(math.radians(80))
    new[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    plain = symmetric_transform(new, src, None)
    four = symmetric_transform(new, src, 4)
    assert math.degrees(pose_distance(plain, np.eye(4))[1]) == pytest.approx(80, abs=1e-6)
    assert math.degrees(pose_distance(four, np.eye(4))[1]) == pytest.approx(10, abs=1e-6)
    # A cube rolled onto its side is still a cube: no rotation needed.
    rolled = src.copy()
    rolled[:3, :3] = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    assert pose_distance(symmetric_transform(rolled, src, CUBE), np.eye(4))[1] < 1e-9
    # Whatever the symmetry, the object's origin goes where it is now.
    for sym in (None, 4, 0, CUBE):
        T = symmetric_transform(new, src, sym, upright=True)
        assert np.allclose(T[:3, :3] @ src[:3, 3] + T[:3, 3], new[:3, 3])


def test_interpolation_is_linear_in_position_and_slerp_in_rotation():
    a, b = top_down((0, 0, 1), 0.0), top_down((0.1, -0.2, 1.1), 1.2)
    path = interpolate(a, b, 6)
    assert np.allclose(path[-1], b)
    assert np.allclose(np.diff(path[:, :3, 3], axis=0), (b[:3, 3] - a[:3, 3]) / 6)
    angles = [pose_distance(a, p)[1] for p in path]
    assert np.allclose(np.diff(angles), 1.2 / 6, atol=1e-9)


# ---- retargeting -------------------------------------------------------------------------------------
def test_retargeting_onto_the_source_scene_reproduces_the_source(stack):
    se3 = SE3Retarget(1, offset_range=(0, 0), action_noise=0.0, final_hold_steps=0)
    r = se3.retargeter(stack)
    for i in (0, 3):
        src = stack[i]
        trial = r.attempt(0, 100 + i, initial_state=src.states[0], source=i)
        assert trial.success, trial.cause
        assert all(seg["bridge_steps"] == 0 for seg in trial.segments)
        assert all(np.allclose(seg["transform"], np.eye(4), atol=1e-9) for seg in trial.segments)
        ep = trial.episode
        n = min(len(ep), len(src))
        assert abs(len(ep) - len(src)) <= 2
        gap = np.linalg.norm(ep.datagen.eef_pose[:n, :3, 3] - src.datagen.eef_pose[:n, :3, 3], axis=1)
        assert gap.max() < 1e-3


def test_generated_demos_succeed_replay_and_record_provenance(stack):
    out, report = SE3Retarget(4).generate(stack, seed=3)
    assert len(out) == 4 and report.successes == 4 and report.attempts >= 4
    assert sum(report.causes.values()) == report.attempts
    # Per source: the kept demos' own provenance says which source each followed.
    followed = Counter(ep.provenance.params["segments"][0]["source"] for ep in out)
    assert {k: v["successes"] for k, v in report.by_source.items() if v["successes"]} == dict(followed)
    assert sum(v["attempts"] for v in report.by_source.values()) == report.attempts  # one source a trial
    env = TaskEnv(make_task("stack_three"))
    for ep in out:
        assert ep.provenance.augmentation == "SE3Retarget" and ep.provenance.seed == 3
        segs = ep.provenance.params["segments"]
        assert [s["subtask"] for s in segs] == [0, 1, 2, 3]
        assert {s["source"] for s in segs} <= set(stack.names)
        states = replay_actions(env, ep.states[0], ep.actions)
        assert np.array_equal(states, ep.states)  # bit-exact replay of the generated actions
        succeeded = False
        for state in [*states[1:], env.get_state()]:  # the replay reaches a state where the task is done
            env.set_state(state)
            succeeded |= env.success()
        assert succeeded
        # Scenes are new: object poses differ from every source's start.
        for src in stack:
            assert not np.allclose(
                ep.datagen.object_poses["cube_red"][0], src.datagen.object_poses["cube_red"][0]
            )


def test_same_seed_same_demos_with_two_processes(stack):
    se3 = SE3Retarget(3)
    serial, rep1 = se3.generate(stack, seed=7)
    parallel, rep2 = se3.generate(stack, seed=7, num_workers=2)
    assert rep1.attempts == rep2.attempts and rep1.causes == rep2.causes
    for a, b in zip(serial, parallel, strict=True):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)


def test_delta_and_joint_outputs_reach_the_same_poses(stack):
    # The first seed whose trial 0 succeeds in both action spaces (most do: SE3 success is ~80 %).
    for seed in range(2, 8):
        delta, _ = SE3Retarget(1, mode="attempts", action_kind="delta_eef").generate(stack, seed=seed)
        joint, _ = SE3Retarget(1, mode="attempts", action_kind="joint").generate(stack, seed=seed)
        if len(delta) == 1 and len(joint) == 1:
            break
    assert len(delta) == 1 and len(joint) == 1, "no trial succeeded in both action spaces"
    a, b = delta[0], joint[0]
    assert a.actions.shape[1] == 7 and b.actions.shape[1] == 8
    n = min(len(a), len(b))
    # Same scene and source, so the same commanded poses; each action space tracks them.
    assert np.allclose(a.datagen.target_pose[:20], b.datagen.target_pose[:20], atol=1e-9)
    for ep in (a, b):
        err = np.linalg.norm(ep.datagen.eef_pose[1:, :3, 3] - ep.datagen.target_pose[:-1, :3, 3], axis=1)
        assert np.median(err) < 0.01
    gap = np.linalg.norm(a.datagen.eef_pose[:n, :3, 3] - b.datagen.eef_pose[:n, :3, 3], axis=1)
    assert np.median(gap) < 0.02


def test_fk_recovers_end_effector_poses_from_joint_states(stack):
    env = TaskEnv(make_task("stack_three"))
    ep = stack[0]
    recorded = ep.datagen.eef_pose
    saved = ep.datagen
    try:
        ep.datagen = None
        from rocoda_torch.episodes import EpisodeSet

        src = load_sources(EpisodeSet([ep], stack.meta), env)[0]
    finally:
        ep.datagen = saved
    assert np.allclose(src.eef[:, 0], recorded, atol=1e-6)
    assert np.allclose(src.target[:, 0, :3, 3], saved.target_pose[:, :3, 3], atol=1e-6)


def test_generated_demos_are_sources_again(stack, tmp_path):
    out, _ = SE3Retarget(3).generate(stack, seed=11)
    path = tmp_path / "generated.hdf5"
    write_robomimic(out, path)
    again = read_robomimic(path)
    assert again.names == ["demo_0", "demo_1", "demo_2"]
    second, report = SE3Retarget(2).generate(again, seed=12)
    assert len(second) == 2 and report.success_rate > 0


def test_two_arms_share_one_transform_in_the_handover():
    demos, _ = collect_expert_demos("transport_handover", 6, seed=0, cameras=())
    out, report = SE3Retarget(2).generate(demos, seed=0)
    assert len(out) == 2 and report.successes == 2
    for ep in out:
        segs = ep.provenance.params["segments"]
        sync = [
            s
            for s in segs
            if (s["arm"], s["subtask"]) in {("robot0", 1), ("robot1", 2)} and s["end"] > s["start"]
        ]
        shared = [s for s in sync if s["bridge_steps"] >= 0 and s["start"] == max(x["start"] for x in sync)]
        assert {s["arm"] for s in shared} == {"robot0", "robot1"}
        assert np.allclose(shared[0]["transform"], shared[1]["transform"])
        assert len({s["source"] for s in segs}) == 1
        assert ep.actions.shape[1] == 14


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="selection must be one of"):
        SE3Retarget(1, selection="best")
    with pytest.raises(ValueError, match="offset_range"):
        SE3Retarget(1, offset_range=(5, 2))
    with pytest.raises(ValueError, match="num_demos must be >= 1"):
        SE3Retarget(0)


def place_cubes_in_a_row(scene, rng) -> None:
    """A user pose sampler: the three cubes on a line across the table, in a random order."""
    ys = rng.permutation([-0.15, 0.0, 0.15])
    for name, y in zip(("cube_red", "cube_green", "cube_blue"), ys, strict=True):
        scene.set_object_pose(name, [0.05, y, 0.821], [1.0, 0.0, 0.0, 0.0])


def test_user_pose_sampler_places_the_new_scenes(stack):
    out, _ = SE3Retarget(2, pose_sampler=place_cubes_in_a_row).generate(stack, seed=4)
    assert len(out) == 2
    for ep in out:
        start = {n: ep.datagen.object_poses[n][0][:3, 3] for n in ("cube_red", "cube_green", "cube_blue")}
        assert sorted(round(p[1], 2) for p in start.values()) == [-0.15, 0.0, 0.15]
        assert all(abs(p[0] - 0.05) < 0.005 for p in start.values())
    assert (
        SE3Retarget(1, pose_sampler=place_cubes_in_a_row)
        .config()["pose_sampler"]
        .endswith("place_cubes_in_a_row")
    )


def test_subtasks_from_gripper_phases_with_inferred_targets(stack):
    se3 = SE3Retarget(3, subtasks="phases")
    r = se3.retargeter(stack)
    inferred = [(s.signal, s.target) for s in r.arm_subtasks["robot0"]]
    assert inferred == [
        ("robot0_phase0_end", "cube_green"),  # reach: the fingers close on green
        ("robot0_phase1_end", "cube_red"),  # carry: green is let go onto red
        ("robot0_phase2_end", "cube_blue"),
        ("robot0_phase3_end", "cube_green"),
        (None, None),  # the retreat
    ]
    out, report = se3.generate(stack, seed=0)
    assert len(out) == 3 and report.successes == 3
    with pytest.raises(ValueError, match="subtasks must be"):
        SE3Retarget(1, subtasks="signals")


def test_kept_demos_end_with_the_tower_standing(stack):
    """Checked from the stored states alone: at every kept demo's last state (and after its last action)
    the three cubes stand in order, centred on each other and 2 x 0.021 m apart."""
    out, _ = SE3Retarget(12).generate(stack, seed=7)
    env = TaskEnv(make_task("stack_three"))
    slices = [env.scene.object_qpos_slice(n) for n in ("cube_red", "cube_green", "cube_blue")]
    for ep in out:
        env.set_state(ep.states[0])
        for a in ep.actions:
            env.step(a)
        for state in (ep.states[-1], env.get_state()):
            red, green, blue = (state[1:][s][:3] for s in slices)
            for lower, upper in ((red, green), (green, blue)):
                assert np.linalg.norm(upper[:2] - lower[:2]) < 0.021, ep.name
                assert abs(upper[2] - lower[2] - 0.042) < 0.004, ep.name


def test_weak_sources_are_those_failing_far_more_often_than_all_trials():
    report = GenerationReport(
        attempts=40,
        successes=30,
        causes={"success": 30, "task not achieved": 10},
        action_kind="delta_pose",
        by_source={
            "demo_0": {"attempts": 12, "successes": 11},
            "demo_1": {"attempts": 12, "successes": 12},
            "demo_2": {"attempts": 10, "successes": 4},  # fails 60 %, all trials 25 %
            "demo_3": {"attempts": 4, "successes": 2},  # 50 %, but too few trials to say
            "demo_4": {"attempts": 2, "successes": 1},
        },
    )
    assert report.weak_sources() == ["demo_2"]
    assert report.weak_sources(min_attempts=4) == ["demo_2", "demo_3"]
    assert report.weak_sources(factor=3.0) == []
