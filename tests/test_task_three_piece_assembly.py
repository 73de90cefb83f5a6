"""The `three_piece_assembly` task on real MuJoCo: sockets that only take a piece turned their way, the
expert, the causal phases, and SE3Retarget. Assembly is judged from the raw state (qpos read by address,
poses rebuilt with numpy), not by the task's own predicates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from raw_state import body_pose

import rocoda_torch  # noqa: F401  (sets MUJOCO_GL before mujoco loads)
from rocoda_torch.sim.record import collect_expert_demos, episode_rng, record_expert
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.sim.tasks.three_piece_assembly import (
    BASE_FLOOR,
    BASE_SOCKET_INNER,
    BLOCK_HALF,
    PEG_HALF,
    SOCKET1_INNER,
)
from rocoda_torch.transforms import CausalResample, SE3Retarget

P = frozenset


def sits_in(model, state, piece, support, depth) -> bool:
    """`piece`'s centre `depth` above `support`'s origin, within 4 mm, turned its way (mod 180 deg)."""
    qpos = state[1 : 1 + model.nq]
    (p, Rp), (s, Rs) = body_pose(model, qpos, piece), body_pose(model, qpos, support)
    rel = Rs.T @ (p - s)
    R = Rs.T @ Rp
    yaw = math.atan2(R[1, 0], R[0, 0])
    turned = abs((yaw + math.pi / 2) % math.pi - math.pi / 2) < 0.1
    return bool(np.all(np.abs(rel[:2]) < 0.004) and abs(rel[2] - depth) < 0.004 and turned and R[2, 2] > 0.99)


def assembled(model, state) -> bool:
    return sits_in(model, state, "piece_1", "base", 2 * BASE_FLOOR + BLOCK_HALF[2]) and sits_in(
        model, state, "piece_2", "piece_1", BLOCK_HALF[2] + PEG_HALF[2]
    )


@pytest.fixture(scope="module")
def env() -> TaskEnv:
    return TaskEnv(make_task("three_piece_assembly"))


@pytest.fixture(scope="module")
def demos():
    demos, _ = collect_expert_demos("three_piece_assembly", 6, seed=1, cameras=())
    return demos


def test_sockets_are_a_few_millimetres_wider_than_their_pegs():
    assert np.allclose(np.subtract(BASE_SOCKET_INNER, BLOCK_HALF[:2]), 0.003)
    assert np.allclose(np.subtract(SOCKET1_INNER, PEG_HALF[:2]), 0.003)
    # Rectangular, so the orientation is constrained (to one of two headings).
    assert PEG_HALF[0] != PEG_HALF[1] and BLOCK_HALF[0] != BLOCK_HALF[1]


@pytest.mark.parametrize(("seed", "index"), [(0, 0), (0, 1), (5, 3)])
def test_expert_assembles(env, seed, index):
    attempt = record_expert(env, seed, index)
    assert attempt.success, f"expert failed on ({seed}, {index})"
    states = attempt.episode.states
    assert not assembled(env.model, states[0]) and assembled(env.model, states[-1])
    first = {k: int(np.argmax(v)) for k, v in attempt.episode.datagen.subtask_term_signals.items()}
    assert first["grasp_1"] < first["insert_1"] < first["grasp_2"] < first["insert_2"]


def test_a_piece_turned_across_its_socket_does_not_go_in(env):
    env.reset(episode_rng(0, 0))
    scene = env.scene
    T = scene.object_pose_matrix("base")
    yaw = math.atan2(T[1, 0], T[0, 0]) + math.pi / 2  # a quarter turn off the socket
    centre = T[:3, :3] @ np.array([0.0, 0.0, 2 * BASE_FLOOR + BLOCK_HALF[2] + 0.03]) + T[:3, 3]
    scene.set_object_pose("piece_1", centre, np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]))
    env.set_state(scene.get_state())
    for _ in range(30):
        env.step(np.r_[np.zeros(6), -1.0])
    state = scene.get_state()
    assert not sits_in(env.model, state, "piece_1", "base", 2 * BASE_FLOOR + BLOCK_HALF[2])
    assert not env.signals()["insert_1"]


def test_phases_and_partitions(demos):
    g = CausalResample(num_per_episode=2).prepare(demos).graphs
    expected = {
        0: {P({"base"}), P({"piece_2"})},  # reaching for piece 1
        1: {P({"piece_2"})},  # putting piece 1 into the base
        2: {P({"base", "piece_1"})},  # reaching for piece 2: the base and piece 1 move as one
        3: set(),  # putting piece 2 into piece 1
        4: {P({"base", "piece_1", "piece_2"})},  # retreating from the assembly
    }
    for k, parts in expected.items():
        assert set(g.resampleable([(k,)])) == parts, k


def test_se3_retarget_assembles_in_new_scenes(env, demos):
    out, report = SE3Retarget(2, max_attempts=20).generate(demos, seed=0)
    assert len(out) == 2, report.causes
    for ep in out:
        assert assembled(env.model, ep.states[-1])


def test_held_object_correction_is_what_makes_tight_insertions_work(demos):
    """MimicGen's replay moves the hand's path only; a piece that sits a few millimetres differently in the
    fingers than in the source then misses a 3 mm socket. Correcting for the held object fixes that."""
    rates = {}
    for corrected in (True, False):  # MimicGen's default action noise (0.05) in both
        out, _ = SE3Retarget(20, mode="attempts", held_object_correction=corrected).generate(demos, seed=4)
        rates[corrected] = len(out) / 20
    assert rates[True] >= 0.5 and rates[False] <= 0.2, rates
