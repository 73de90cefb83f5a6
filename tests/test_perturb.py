"""The missed_grasp perturbation: the expert's own grasp, replayed with the perturbation, closes on air
(checked from the cube's pose, the fingers' opening and the task's grasp signal, against the same replay
unperturbed); and rollouts under the variant count the re-grasps of a policy that retries."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rocoda_torch.eval import ACTPolicy
from rocoda_torch.eval.perturb import MissedGrasp
from rocoda_torch.eval.rollout import grasp_target, run_rollouts, variant_configs
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task


@pytest.fixture(scope="module")
def demo():
    demos, _ = collect_expert_demos("stack_three", 1, seed=0, cameras=())
    return demos[0]


def replay(demo, perturb: bool):
    env = TaskEnv(make_task("stack_three"))
    arm, signal, target = grasp_target(env.task)
    env.start_episode(np.asarray(demo.states[0]))
    miss = MissedGrasp(env, arm, target, np.random.default_rng(0)) if perturb else None
    fingers = env.controllers[arm].finger_qpos_idx
    grasped, trace = False, []
    for action in np.asarray(demo.actions):
        if miss is not None:
            before = env.scene.object_pose(target)[0]
            miss.before_step(float(action[6]), grasped)
            jump = env.scene.object_pose(target)[0] - before
            if np.any(jump):
                trace.append(("moved", jump))
        env.step(action)
        grasped = grasped or env.signals()[signal]
        trace.append(("fingers", float(np.abs(env.scene.data.qpos[fingers]).sum())))
    return env, miss, grasped, trace


def test_the_replayed_expert_grasp_closes_on_air_once_its_cube_slides_away(demo):
    _, _, grasped_plain, plain = replay(demo, perturb=False)
    env, miss, grasped, trace = replay(demo, perturb=True)
    assert grasped_plain and not grasped
    assert miss.triggered and miss.moved
    jumps = [j for kind, j in trace if kind == "moved"]
    assert len(jumps) == 1  # once, on the support: 8 cm sideways, no height change
    assert np.linalg.norm(jumps[0][:2]) == pytest.approx(0.08) and jumps[0][2] == 0.0
    # The fingers shut on air, where at the same step of the unperturbed replay the cube held them apart.
    shut = [v for kind, v in trace if kind == "fingers"]
    held = [v for kind, v in plain if kind == "fingers"]
    t = int(np.argmin(shut))
    assert shut[t] < 0.5 * held[t]
    # The cube stays where it was slid to, on the table: its resting height, 8 cm from its first place.
    qp = env.scene.object_qpos_slice("cube_green")
    start = np.asarray(demo.states[0])[1 + qp.start : 1 + qp.start + 3]
    end = env.scene.object_pose("cube_green")[0]
    assert end[2] == pytest.approx(start[2], abs=2e-3)
    assert np.linalg.norm(end[:2] - start[:2]) == pytest.approx(0.08, abs=0.01)


GREEN = slice(7, 10)  # cube_green's position in stack_three's "object" observation (red, green, blue)


class ScriptedGrasp(ACTPolicy):
    """A reactive grasp of the green cube from the observations: over it, down, close, lift. With
    `retry`, fingers that shut on nothing open again (gripper command `reopen`) and the approach starts
    over (a re-grasp)."""

    def __init__(self, retry: bool, reopen: float = -1.0):
        dims = {"robot0_eef_pos": 3, "object": 21, "robot0_gripper_qpos": 2}
        super().__init__(obs_keys=list(dims), obs_dims=dims, action_dim=7, chunk=1)
        self.retry, self.reopen = retry, reopen
        self.retried: list[bool] = []
        self.phase: list[str] = []
        self.count: list[int] = []

    def predict_chunk(self, obs):
        eef = obs["obs"]["robot0_eef_pos"][:, -1].double()
        cube = obs["obs"]["object"][:, -1, GREEN].double()
        opening = obs["obs"]["robot0_gripper_qpos"][:, -1].double().abs().sum(-1)
        if len(self.phase) != len(eef):
            self.phase, self.count = ["approach"] * len(eef), [0] * len(eef)
            self.retried = [False] * len(eef)
        actions = torch.zeros(len(eef), 1, 7)
        for b in range(len(eef)):
            above = cube[b] + torch.tensor([0.0, 0.0, 0.06], dtype=torch.float64)
            if self.phase[b] == "approach":
                goal, close = above, False
                if torch.linalg.norm(eef[b] - above) < 0.01:
                    self.phase[b] = "descend"
            elif self.phase[b] == "descend":
                goal, close = cube[b], False
                if torch.linalg.norm(eef[b] - cube[b]) < 0.008:
                    self.phase[b], self.count[b] = "close", 0
            elif self.phase[b] == "close":
                goal, close = eef[b], True
                self.count[b] += 1
                if self.count[b] >= 15:
                    shut = bool(opening[b] < 0.01)
                    self.phase[b] = "approach" if shut and self.retry else "lift"
                    self.retried[b] |= shut and self.retry
            else:
                goal, close = eef[b] + torch.tensor([0.0, 0.0, 0.05], dtype=torch.float64), True
            actions[b, 0, :3] = (0.6 * (goal - eef[b]) / 0.05).clamp(-1, 1).float()
            actions[b, 0, 6] = 1.0 if close else (self.reopen if self.retried[b] else -1.0)
        return actions


def rollouts(policy, variant):
    kw = {"task": "stack_three", "task_config": {}, "action_kind": "delta_eef", "image_size": (64, 64)}
    out = run_rollouts(
        policy, **kw, num_rollouts=2, batch=2, horizon=220, variant=variant, record_frames=False
    )
    return out, out.summary()


def test_missed_grasp_rollouts_count_the_re_grasps_of_a_policy_that_retries():
    plain, s = rollouts(ScriptedGrasp(retry=True), "in_distribution")
    assert plain.signals["grasp_green"] == [True, True] and plain.regrasp == [False, False]
    assert "perturbed_rate" not in s  # nothing is perturbed in distribution
    retried, s = rollouts(ScriptedGrasp(retry=True), "missed_grasp")
    assert retried.perturbed == [True, True] and s["perturbed_rate"] == 1.0
    assert retried.signals["grasp_green"] == [True, True]  # grasped after all: at the cube's new place
    assert retried.regrasp == [True, True] and s["regrasp_rate_when_perturbed"] == 1.0
    assert retried.reopened_after_miss == retried.grasped_after_miss == [True, True]
    assert s["reopened_rate_when_perturbed"] == 1.0
    assert retried.opened_after_miss == [True, True] and s["opened_rate_when_perturbed"] == 1.0
    stuck, s = rollouts(ScriptedGrasp(retry=False), "missed_grasp")
    assert stuck.perturbed == [True, True]
    assert stuck.signals["grasp_green"] == [False, False] and stuck.regrasp == [False, False]
    assert s["reopened_rate_when_perturbed"] == 0.0  # it never opens again
    assert stuck.grasped_after_miss == [False, False] and s["regrasp_rate_when_perturbed"] == 0.0
    assert s["opened_rate_when_perturbed"] == 0.0


def test_a_gripper_told_to_open_part_way_after_a_miss_does_not_count_as_open_around_the_cube():
    # Command +0.5 puts the Panda's joints at a quarter of their travel: summed 20 mm, a 32 mm gap, the
    # fingers wider than when they shut on air but narrower than the 42 mm cube. Read from the joints here.
    # The horizon ends before the half-open hand comes down on the cube again (it would press the fingers).
    widths: dict[int, list[float]] = {}

    def fingers(i, t, env):
        widths.setdefault(i, []).append(float(env.controllers["robot0"].finger_positions().sum()))

    kw = {"task": "stack_three", "task_config": {}, "action_kind": "delta_eef", "image_size": (64, 64)}
    half = ScriptedGrasp(retry=True, reopen=0.5)
    out = run_rollouts(
        half,
        **kw,
        num_rollouts=2,
        batch=2,
        horizon=60,
        variant="missed_grasp",
        record_frames=False,
        on_step=fingers,
    )
    s = out.summary()
    assert out.perturbed == [True, True] and half.retried == [True, True]
    for w in widths.values():
        shut = int(np.argmax(np.asarray(w) < 0.005))  # closed on air after the miss
        # Opened again part of the way, and short of the cube: a summed 30 mm is a 42 mm gap.
        assert 0.018 < max(w[shut:]) < 0.03 and w[-1] > 0.015
    assert s["reopened_rate_when_perturbed"] == 0.0 and s["opened_rate_when_perturbed"] == 0.0
    assert out.grasped_after_miss == [False, False]


def test_missed_grasp_keeps_the_training_scenes_and_exists_wherever_an_object_is_grasped():
    assert (
        variant_configs("pick_place", {"num_distractors": 1}, "missed_grasp", 2)
        == [{"num_distractors": 1}] * 2
    )
    assert grasp_target(make_task("pick_place"))[1:] == ("grasp", "tomato_sauce")
