"""Files recorded by robosuite 1.5.2 itself (tests/fixtures/robosuite, made by
scripts/record_robosuite_fixture.py): served as recorded, simulated from their own model_file, augmented,
and checked with plain MuJoCo calls and, where its environment is installed, by robosuite itself."""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import mujoco
import numpy as np
import pytest
import torch

from rocoda_torch.cli import main
from rocoda_torch.datasets import AugmentedDemoDataset
from rocoda_torch.io import read_robomimic
from rocoda_torch.sim import native
from rocoda_torch.sim.boundary import SimOptions, make_env
from rocoda_torch.sim.model_file import asset_roots, prepare_xml
from rocoda_torch.transforms import CausalResample, SE3Retarget

FIXTURES = Path(__file__).parent / "fixtures" / "robosuite"
FILES = {"panda": FIXTURES / "stack_panda.hdf5", "ur5e": FIXTURES / "stack_ur5e.hdf5"}
ROOT = Path(__file__).resolve().parents[1]
ROBOSUITE_PYTHON = Path(os.environ.get("ROBOSUITE_VENV", ROOT / ".venv-robosuite")) / "bin" / "python"


@pytest.fixture(scope="module", params=sorted(FILES))
def recorded(request):
    return request.param, read_robomimic(FILES[request.param])


@pytest.fixture(scope="module")
def envs():
    return {name: make_env(read_robomimic(path)) for name, path in FILES.items()}


def plain_model(path: Path) -> mujoco.MjModel:
    """The recorded model compiled by plain MuJoCo (asset paths re-pointed to this machine's install),
    stepping as the MuJoCo 3 it was recorded with (one contact per convex mesh pair)."""
    with h5py.File(path, "r") as f:
        xml = f["data/demo_0"].attrs["model_file"]
    model = mujoco.MjModel.from_xml_string(prepare_xml(xml, asset_roots()))
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    return model


def test_plain_dataset_serves_the_recorded_frames_and_obs_upright(recorded):
    name, _ = recorded
    ds = AugmentedDemoDataset(
        FILES[name],
        [],
        cameras=["agentview", "robot0_eye_in_hand"],
        obs_horizon=2,
        action_horizon=4,
        progress=False,
    )
    assert ds.frame_source == "recorded" and ds._flipped  # robosuite's raw frames are upside down
    with h5py.File(FILES[name], "r") as f:
        for index in (0, 5, len(ds) - 1):
            item = ds[index]
            ep = f[f"data/{item['episode']}"]
            t = item["t"]
            frames = np.clip(np.arange(t - 1, t + 1), 0, None)
            for cam in ("agentview", "robot0_eye_in_hand"):
                raw = ep[f"obs/{cam}_image"][()][frames][:, ::-1]  # flipped upright, by hand
                got = (item["images"][cam] * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
                assert np.array_equal(got, raw)
            for key in ("robot0_eef_pos", "object", "robot0_joint_pos"):
                assert np.allclose(item["obs"][key].numpy(), ep[f"obs/{key}"][()][frames], atol=1e-6)
            assert torch.equal(item["obs_is_pad"], torch.tensor([t == 0, False]))


def test_rerender_matches_recorded_frames(recorded, envs):
    """A re-render of recorded states against robosuite's own frames (posed one physics step back, as
    robosuite 1.5 renders them). Everything but the floor plane matches to a fraction of a grey level;
    MuJoCo 4 lays the floor's uniform texture out differently from the MuJoCo 3.3.7 that recorded the file
    (its tile lines shift), about 25 levels on the few floor pixels, so it is measured apart."""
    name, episodes = recorded
    env = envs[name]
    floor = env.model.geom("floor").id
    for cam in ("agentview", "robot0_eye_in_hand"):
        whole, off_floor = [], []
        for ep in episodes:
            for t in np.linspace(0, len(ep) - 1, 4).astype(int):
                env.set_render_state(np.asarray(ep.states)[t])
                render = env.scene.render(cam, 84, 84).astype(np.float64)[::-1]
                seg = env.scene.render(cam, 84, 84, segmentation=True)[::-1, :, 0]
                recorded_frame = np.asarray(ep.obs[f"{cam}_image"][t], dtype=np.float64)
                diff = np.abs(render - recorded_frame).mean(axis=-1)
                whole.append(diff.mean())
                off_floor.append(diff[seg != floor].mean())
        assert np.mean(off_floor) <= 0.25, (cam, off_floor)
        assert np.mean(whole) <= 1.6, (cam, whole)


def test_frames_without_reflections_differ_from_the_full_render_only_on_the_floor(recorded, envs):
    """SimOptions(reflections=False): the reflective floor stops mirroring the scene (the render's cost,
    docs/external.md), every other pixel is the full render's, the episodes' stages are unaffected, and the
    full render of another simulator of the same file keeps its reflections (models are shared)."""
    name, episodes = recorded
    full = envs[name]
    fast = make_env(episodes, options=SimOptions(reflections=False))
    assert full.model.mat_reflectance.max() > 0  # robosuite's floor reflects: the check below can fail
    assert fast.model.mat_reflectance.max() == 0
    assert SimOptions(reflections=False).config() == SimOptions().config()  # episode caches are shared
    assert SimOptions(reflections=False).render_key() != SimOptions().render_key()
    floor = full.model.geom("floor").id
    on_floor, off_floor, recorded_diff = [], [], []
    for ep in list(episodes)[:2]:
        for t in (0, len(ep) // 2):
            state = np.asarray(ep.states)[t]
            renders = []
            for env in (full, fast):
                env.set_render_state(state)
                renders.append(env.scene.render("agentview", 84, 84).astype(np.float64))
            seg = full.scene.render("agentview", 84, 84, segmentation=True)[:, :, 0]
            diff = np.abs(renders[0] - renders[1]).mean(axis=-1)
            on_floor.append(diff[seg == floor].mean())
            off_floor.append(diff[seg != floor].mean())
            recorded_frame = np.asarray(ep.obs["agentview_image"][t], dtype=np.float64)
            recorded_diff.append(np.abs(renders[1][::-1] - recorded_frame).mean())
    assert np.mean(on_floor) > 0.2, on_floor  # the arm's reflection is gone
    assert np.mean(off_floor) < 0.05, off_floor
    assert np.mean(recorded_diff) <= 1.6, recorded_diff  # as the full render's bound above
    with pytest.raises(TypeError, match="reflections must be True or False"):
        SimOptions(reflections="no")


def test_a_recoloured_recorded_scene_leaves_other_simulators_of_the_file_as_they_were(recorded, envs):
    """Compiled models are cached per process: a scene's appearance changes (here an object recoloured,
    as an evaluation variant does) must stay in its own simulator."""
    name, episodes = recorded
    other = envs[name]
    mine = make_env(episodes)
    state = np.asarray(episodes[0].states)[0]
    other.set_render_state(state)
    before = other.scene.render("agentview", 84, 84).copy()
    obj = next(e.name for e in mine.scene.entities if e.kind == "object")
    geoms = mine.scene.entity_geoms(obj)
    rgba_before = other.model.geom_rgba[geoms].copy()
    mine.scene.set_entity_rgba(obj, (1.0, 0.0, 1.0, 1.0))
    mine.set_render_state(state)
    recoloured = mine.scene.render("agentview", 84, 84)
    assert np.abs(recoloured.astype(int) - before.astype(int)).mean() > 0.05  # the check below can fail
    np.testing.assert_array_equal(other.model.geom_rgba[geoms], rgba_before)
    other.set_render_state(state)
    np.testing.assert_array_equal(other.scene.render("agentview", 84, 84), before)


def test_recorded_scene_is_understood(recorded, envs):
    name, episodes = recorded
    env = envs[name]
    spec = env.scene.arm_specs["robot0"]
    assert spec.drive == "torque" and spec.dof == (7 if name == "panda" else 6)
    assert spec.tcp_site == "gripper0_right_grip_site"
    assert set(env.objects) == {"cubeA", "cubeB"}
    assert env.signal_agreement["grasp"] >= 0.95
    assert [s.target for s in env.subtasks] == ["cubeA", "cubeB"]
    for ep in episodes:  # every recorded demo ends stacked, so the learned success holds there ...
        env.set_state(np.asarray(ep.states)[-1])
        assert env.success()
        env.set_state(np.asarray(ep.states)[0])  # ... and not at the start
        assert not env.success()
    # The recorded low-dim keys robosuite computes from positions are reproduced from the states (to a few
    # mm where fast: robosuite reads body positions one physics substep behind the state it records).
    ep = episodes[1]
    values = env.recipes.compute(np.asarray(ep.states))
    for key in ("robot0_eef_pos", "robot0_eef_quat", "object", "gripper_to_cubeA", "robot0_joint_pos_cos"):
        recorded_key = np.asarray(ep.obs[key])
        err = np.minimum(np.abs(values[key] - recorded_key), np.abs(values[key] + recorded_key))
        assert np.percentile(err, 99) < 2e-3 and err.max() < 1e-2 and err.mean() < 2e-4, key
    assert "robot0_joint_acc" in env.recipes.unexplained  # needs the dynamics: never faked


def test_replay_of_recorded_actions_redoes_the_task(recorded, envs):
    name, episodes = recorded
    env = envs[name]
    ep = episodes[0]
    env.start_episode(np.asarray(ep.states)[0])
    for action in np.asarray(ep.actions):
        env.step(action)
    states = env.get_state()
    # Checked from the state alone: cubeA sits on cubeB (their centres 0.02 + 0.025 m apart).
    m = env.model
    a = states[1:][env.scene.object_qpos_slice("cubeA")][:3]
    b = states[1:][env.scene.object_qpos_slice("cubeB")][:3]
    assert np.linalg.norm(a[:2] - b[:2]) < 0.035 and abs(a[2] - b[2] - 0.045) < 0.006, (a, b, m.nq)


def test_causal_resample_on_a_recorded_file_passes_a_plain_physics_check(recorded):
    name, episodes = recorded
    transform = CausalResample(num_per_episode=2)
    out, stats = transform.generate(episodes)
    assert sum(stats.accepted.values()) > 0
    model = plain_model(FILES[name])
    data = mujoco.MjData(model)
    body = {n: model.body(n).id for n in ("cubeA_main", "cubeB_main")}
    robot = {b for b in range(model.nbody) if (model.body(b).name or "").startswith(("robot0_", "gripper0_"))}
    changed = 0
    for cf in out:
        src = episodes[cf.provenance.source_demo]
        moved = np.any(cf.states != np.asarray(src.states), axis=0)
        joints = lambda prefix: (
            1
            + np.array(
                [model.jnt_qposadr[j] for j in range(model.njnt) if model.joint(j).name.startswith(prefix)]
            )
        )
        assert not moved[joints("robot0_")].any()  # the arm's joints bit-identical
        # The fingers change only where the gripper factorisation took their opening from a donor.
        swapped = np.zeros(len(cf), dtype=bool)
        for a in cf.provenance.params["gripper_assignments"]:
            swapped[a["start"] : a["end"]] = True
        fingers = joints("gripper0_")
        assert np.array_equal(cf.states[~swapped][:, fingers], np.asarray(src.states)[~swapped][:, fingers])
        changed += bool(moved.any())
        for a in cf.provenance.params["assignments"]:
            for state in cf.states[a["start"] : a["end"]]:
                data.qpos[:] = state[1 : 1 + model.nq]
                mujoco.mj_forward(model, data)
                for c in data.contact[: data.ncon]:
                    b1, b2 = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
                    for obj in a["partition"]:
                        ob = body[f"{obj}_main"]
                        other = b2 if b1 == ob else b1 if b2 == ob else None
                        if other is not None and c.dist < 0:  # touching, not merely within the margin
                            assert other not in robot, f"{cf.name}: resampled {obj} touches the robot"
                            assert -c.dist < 3e-3, f"{cf.name}: {obj} sinks {-c.dist * 1000:.1f} mm"
    assert changed >= len(out) // 2


def test_a_trial_on_a_recorded_file_is_the_same_whatever_ran_before_it_in_the_process():
    # Trial t draws from (seed, t) alone, so the demos do not depend on how trials are spread over workers:
    # a fresh process (a worker's first trial) and one that ran other trials first make the same demo.
    episodes = read_robomimic(FILES["panda"]).without_frames()
    used = SE3Retarget(4, mode="attempts").retargeter(episodes)
    for i in range(3):
        used.attempt(0, i)
    after_others = used.attempt(0, 3)
    first = SE3Retarget(4, mode="attempts").retargeter(episodes).attempt(0, 3)
    assert after_others.cause == first.cause and after_others.steps == first.steps
    if first.episode is not None:
        assert np.array_equal(np.asarray(after_others.episode.states), np.asarray(first.episode.states))
        assert np.array_equal(np.asarray(after_others.episode.actions), np.asarray(first.episode.actions))


def test_se3_retarget_on_a_recorded_file_makes_demos_that_stack(recorded):
    _, episodes = recorded
    out, report = SE3Retarget(3, max_attempts=12).generate(episodes)
    assert report.successes == len(out) >= 1
    env = make_env(episodes)
    qa, qb = env.scene.object_qpos_slice("cubeA"), env.scene.object_qpos_slice("cubeB")
    for ep in out:
        assert ep.attrs["model_file"] == episodes[0].attrs["model_file"]
        last = np.asarray(ep.states)[-1][1:]
        a, b = last[qa][:3], last[qb][:3]
        # Flat on cubeB (0.02 + 0.025 m above its centre), its centre over the top face (half-diagonal 0.035).
        assert np.linalg.norm(a[:2] - b[:2]) < 0.035 and abs(a[2] - b[2] - 0.045) < 0.006
        # Replaying its actions from its first state in a fresh simulator ends stacked too.
        env.start_episode(np.asarray(ep.states)[0])
        for action in np.asarray(ep.actions):
            env.step(action)
        end = env.get_state()[1:]
        assert (
            np.linalg.norm(end[qa][:2] - end[qb][:2]) < 0.035 and abs(end[qa][2] - end[qb][2] - 0.045) < 0.006
        )


def test_augment_writes_a_file_that_reads_back(tmp_path, capsys):
    out = tmp_path / "augmented.hdf5"
    code = main(
        [
            "augment",
            str(FILES["panda"]),
            "--out",
            str(out),
            "--se3",
            "2",
            "--causal",
            "1",
            "--render",
            "agentview",
            "--size",
            "64",
            "--quiet",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    back = read_robomimic(out)
    assert summary["se3"]["successes"] == 2 and len(back) == 2 + summary["causal"]["counterfactuals"]
    source = read_robomimic(FILES["panda"])
    with h5py.File(out, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args == source.meta.env_args
        for demo in f["data"].values():
            assert demo["obs/agentview_image"].shape[1:] == (64, 64, 3)
            assert demo["states"].shape[1] == source[0].states.shape[1]
            assert demo.attrs["model_file"] == source[0].attrs["model_file"]
    assert main(["augment", str(FILES["panda"]), "--out", str(out), "--quiet"]) == 2  # exists
    assert "exists" in capsys.readouterr().err


@pytest.mark.skipif(
    not ROBOSUITE_PYTHON.exists() and os.environ.get("ROCODA_REQUIRE_ROBOSUITE") != "1",
    reason="robosuite's own environment (.venv-robosuite) is not installed",
)
def test_robosuite_loads_augmented_demos_and_judges_them_successful(tmp_path):
    out = tmp_path / "augmented.hdf5"
    assert main(["augment", str(FILES["panda"]), "--out", str(out), "--se3", "2", "--quiet"]) == 0
    result = subprocess.run(
        [str(ROBOSUITE_PYTHON), str(ROOT / "scripts" / "robosuite_check.py"), str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )
    assert result.returncode == 0, result.stderr[-2000:]
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith('{"demo"')]
    assert len(rows) == 2
    for row in rows:
        # robosuite rebuilds the scene from our model_file, takes our states as they are, and its own
        # success check holds at the last state of each generated demo.
        assert row["loaded"] and row["max_abs_state_diff"] == 0.0, row
        assert row["success_last"], row


def test_inspect_reports_what_the_library_understood(capsys):
    assert main(["inspect", str(FILES["ur5e"]), "--json"]) == 0
    scene = json.loads(capsys.readouterr().out)["scene"]
    assert scene["simulator"] == "recorded model_file" and scene["assets"].startswith("found under")
    arm = scene["arms"]["robot0"]
    assert arm["drive"] == "torque" and len(arm["joints"]) == 6 and len(arm["fingers"]) == 6
    assert scene["objects"] == {"cubeA": "cubeA_main", "cubeB": "cubeB_main"}
    assert scene["signals"] == {"grasp": "robot0 grasps cubeA"}
    assert "robot0_joint_acc" in scene["not_recomputable_obs"]


def test_dataset_with_online_counterfactuals_renders_them_in_workers():
    from torch.utils.data import DataLoader

    ds = AugmentedDemoDataset(
        FILES["panda"],
        [CausalResample(mode="online")],
        cameras=["agentview"],
        obs_horizon=2,
        progress=False,
    )
    assert ds.frame_source == "render" and "robot0_joint_acc" not in ds.obs_keys
    indices = list(range(0, 60, 6))
    loader = DataLoader(torch.utils.data.Subset(ds, indices), batch_size=5, num_workers=2)
    batches = list(loader)
    env = make_env(read_robomimic(FILES["panda"]))
    moved = 0
    for b, start in zip(batches, (0, 5), strict=True):
        for j in range(5):
            i = indices[start + j]
            states = ds.item_states(i)
            # The served object observation is the drawn state's, the frame its render.
            assert np.allclose(
                b["obs"]["object"][j].numpy(), env.recipes.compute(states, ["object"])["object"], atol=1e-5
            )
            env.set_render_state(states[-1])
            frame = torch.from_numpy(env.scene.render("agentview", 84, 84)).permute(2, 0, 1) / 255.0
            assert torch.allclose(b["images"]["agentview"][j, -1], frame, atol=1 / 255)
            source = ds._table().states[
                ds.index.starts[ds.index.window(i).episode] + ds.index.window(i).obs_frames
            ]
            moved += not np.array_equal(states, source)
    assert moved >= 3


def never(scene) -> bool:
    return False


def test_a_users_success_check_replaces_the_learned_one():
    from rocoda_torch.sim.boundary import SimOptions

    episodes = read_robomimic(FILES["panda"])
    out, report = SE3Retarget(1, max_attempts=2, sim=SimOptions(success=never)).generate(episodes)
    assert (
        len(out) == 0
        and report.causes.get("task not achieved", 0)
        + sum(n for c, n in report.causes.items() if "subtask" in c)
        == 2
    )
    assert SE3Retarget(1, sim=SimOptions(success=never)).config()["sim"]["success"].endswith(".never")


def test_gripper_factorisation_changes_fingers_only_where_the_arm_touches_nothing():
    episodes = read_robomimic(FILES["panda"])
    out, _ = CausalResample(num_per_episode=2).generate(episodes, seed=0)
    model = plain_model(FILES["panda"])
    data = mujoco.MjData(model)
    fingers = 1 + np.array(
        [model.jnt_qposadr[model.joint(f"gripper0_right_finger_joint{i}").id] for i in (1, 2)]
    )
    joints = 1 + np.array([model.jnt_qposadr[model.joint(f"robot0_joint{i}").id] for i in range(1, 8)])
    robot = {b for b in range(model.nbody) if model.body(b).name.startswith(("robot0_", "gripper0_"))}
    cubes = {model.body("cubeA_main").id, model.body("cubeB_main").id}
    differing = 0
    for cf in out:
        src = np.asarray(episodes[cf.provenance.source_demo].states)
        assert np.array_equal(cf.states[:, joints], src[:, joints])
        for t in np.flatnonzero(np.abs(cf.states[:, fingers] - src[:, fingers]).max(axis=1) > 0):
            differing += np.abs(cf.states[t, fingers] - src[t, fingers]).max() > 1e-3
            # At such a step the source's gripper touched no cube (so its opening was free to change) ...
            data.qpos[:] = src[t, 1 : 1 + model.nq]
            mujoco.mj_forward(model, data)
            pairs = {
                (int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2]))
                for c in data.contact[: data.ncon]
            }
            assert not any((a in robot and b in cubes) or (b in robot and a in cubes) for a, b in pairs)
            # ... and the new opening is a donor's recorded one at some step.
            recorded = [np.asarray(d.states)[:, fingers] for d in episodes]
            assert any(np.all(r == cf.states[t, fingers], axis=1).any() for r in recorded)
    assert differing > 0


def _robosuite_osc_torques(model, data, ctrl) -> np.ndarray:
    """robosuite OSC_POSE's law written out from its formula, on the arm's own mass-matrix block:
    J^T [Lambda_p (kp e_p - kd v_p); Lambda_r (kp e_r - kd w)] + projected null-space pull + bias."""
    dof = ctrl.dof_idx
    M_full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M_full) if not hasattr(data, "qM") else mujoco.mj_fullM(
        model, M_full, data.qM
    )
    M = M_full[np.ix_(dof, dof)]
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jp, jr, ctrl.site)
    J = np.vstack((jp[:, dof], jr[:, dof]))
    Minv = np.linalg.inv(M)
    lam_p = np.linalg.inv(J[:3] @ Minv @ J[:3].T)
    lam_r = np.linalg.inv(J[3:] @ Minv @ J[3:].T)
    lam = np.linalg.inv(J @ Minv @ J.T)
    R = data.site_xmat[ctrl.site].reshape(3, 3)
    G = ctrl.goal[:3, :3]
    e_p = ctrl.goal[:3, 3] - data.site_xpos[ctrl.site]
    e_r = 0.5 * sum(np.cross(R[:, i], G[:, i]) for i in range(3))
    qd = data.qvel[dof]
    v = J @ qd
    kp, kd = 150.0, 2 * np.sqrt(150.0)
    tau = J[:3].T @ lam_p @ (kp * e_p - kd * v[:3]) + J[3:].T @ lam_r @ (kp * e_r - kd * v[3:])
    jbar = Minv @ J.T @ lam
    null = (np.eye(len(dof)) - J.T @ jbar.T) @ (
        M @ (10.0 * (ctrl.q_rest - data.qpos[ctrl.qpos_idx]) - 2 * np.sqrt(10.0) * qd)
    )
    return tau + null + data.qfrc_bias[dof]


def _formula_torques_after_step1(env, ctrl, state, action) -> np.ndarray:
    """robosuite's torques for `action` from `state`, as the first substep's law sees it (after mj_step1)."""
    env.start_episode(state)
    ctrl.apply_delta(action)
    ctrl.begin_control_step()
    mujoco.mj_step1(env.model, env.scene.data)
    return _robosuite_osc_torques(env.model, env.scene.data, ctrl)


def test_torque_law_is_robosuites_osc_and_its_refresh_interval_trades_little(recorded):
    _, episodes = recorded
    env = make_env(episodes, options=SimOptions(osc_refresh_every=1))
    ctrl = next(iter(env.controllers.values()))
    assert ctrl.refresh_every == 1
    ep = episodes[0]
    states, actions = np.asarray(ep.states), np.asarray(ep.actions)
    for t in (0, 20, 40):
        expected = _formula_torques_after_step1(env, ctrl, states[t], actions[t])
        assert np.allclose(ctrl._torques(), expected, rtol=1e-6, atol=1e-6), t
    # Refreshing the law's matrices every 5 substeps (half the Python law's cost) instead of every one
    # (the default): the replayed arm stays within a few mrad of the exact law's over a whole demo.
    paths = {}
    for every in (1, 5):
        env = make_env(episodes, options=SimOptions(osc_refresh_every=every))
        env.start_episode(states[0])
        qi = next(iter(env.controllers.values())).qpos_idx
        path = []
        for a in actions:
            env.step(a)
            path.append(env.get_state()[1:][qi])
        paths[every] = np.array(path)
    assert np.abs(paths[5] - paths[1]).max() < 0.02
    with pytest.raises(ValueError, match="osc_refresh_every"):
        SimOptions(osc_refresh_every=0)


def _require_native():
    if not native.enabled():
        if os.environ.get("ROCODA_REQUIRE_NATIVE") == "1":  # `make test`: setup installs a C compiler
            pytest.fail("the compiled torque controller (rocoda_torch/sim/osc_native.c) did not build")
        pytest.skip("no C compiler here: torque-driven arms use the Python law")


def test_compiled_control_step_computes_robosuites_law(recorded):
    """osc_native.c runs a control step's substeps with the law in C: its first substep's torques are
    robosuite's formula, its law matrix is the Python law's in both drives (pose and joint targets), and
    a recorded demo replays to the joints the Python law reaches (they differ in the order of sums)."""
    _require_native()
    _, episodes = recorded
    ep = episodes[0]
    states, actions = np.asarray(ep.states), np.asarray(ep.actions)
    env = make_env(episodes, options=SimOptions(osc_refresh_every=1))
    ctrl = next(iter(env.controllers.values()))
    m, d = env.model, env.scene.data
    for t in (0, 20, 40):
        lo, hi = m.actuator_ctrlrange[ctrl.act_idx].T  # robosuite clips to the actuators' ranges
        expected = np.clip(_formula_torques_after_step1(env, ctrl, states[t], actions[t]), lo, hi)
        env.start_episode(states[t])
        env.control_log = []
        env.step(actions[t])
        env.control_log, (log,) = None, env.control_log
        assert env._native, "the compiled step ran"
        assert np.allclose(log[0, ctrl.act_idx], expected, rtol=1e-6, atol=1e-6), t
    lib = native.library()
    for joint_goal in (None, states[30, 1:][ctrl.qpos_idx] + 0.05):
        env.start_episode(states[30])
        if joint_goal is None:
            ctrl.apply_delta(actions[30])
        else:
            ctrl.apply_joints(joint_goal, -1.0)
        arm = ctrl.native_arm()
        ctrl.begin_control_step()
        ctrl.update_native_arm(arm)
        mujoco.mj_step1(m, d)
        assert lib.rocoda_law_matrix(m._address, d._address, ctypes.byref(arm)) == 0
        python_law = ctrl._law_matrix()
        assert np.abs(ctrl._native_buffers["law"] - python_law).max() <= 1e-12 * np.abs(python_law).max()
    paths = {}
    for compiled in (True, False):
        env = make_env(episodes)
        env.native_control = compiled
        env.start_episode(states[0])
        qi = next(iter(env.controllers.values())).qpos_idx
        paths[compiled] = np.array([(env.step(a), env.get_state()[1:][qi])[1] for a in actions])
        assert bool(env._native) == compiled
    assert np.abs(paths[True] - paths[False]).max() < 1e-3
    next(iter(env.controllers.values())).refresh_every = 0
    env.native_control = True
    with pytest.raises(ValueError, match="refresh_every must be >= 1"):
        env.step(actions[0])


def test_without_a_compiler_the_python_law_runs_and_says_so(tmp_path):
    """Where osc_native.c cannot be built (here: `CC` names no program, and a fresh cache has no library
    built before), a warning says why and torque-driven arms step with the Python law."""
    script = (
        "import warnings, numpy as np\n"
        "from rocoda_torch.io import read_robomimic\n"
        "from rocoda_torch.sim import native\n"
        "from rocoda_torch.sim.boundary import make_env\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    assert native.library() is None\n"
        "print(caught[0].message)\n"
        f"eps = read_robomimic({str(FILES['panda'])!r})\n"
        "env = make_env(eps)\n"
        "env.start_episode(np.asarray(eps[0].states)[0])\n"
        "env.step(np.asarray(eps[0].actions)[0])\n"
        "assert env._native is False\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", script],
        env={**os.environ, "CC": str(tmp_path / "no-such-cc"), "ROCODA_CACHE": str(tmp_path / "cache")},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert "no-such-cc could not run" in run.stdout and "Python law" in run.stdout


def test_waiting_for_the_torque_driven_hand_keeps_more_trials(recorded):
    """robosuite's compliant arm lags a moved path recorded at its top speed; with MimicGen's timing it
    opens the gripper before it is over cubeB. Waiting for the hand keeps more of the same 20 trials."""
    _, episodes = recorded
    kept = {}
    for wait in ("never", "torque_arms"):
        r = SE3Retarget(20, mode="attempts", wait_for_hand=wait).retargeter(episodes.without_frames())
        kept[wait] = sum(r.attempt(0, i).success for i in range(20))
    assert kept["torque_arms"] > kept["never"], kept
    with pytest.raises(ValueError, match="wait_for_hand"):
        SE3Retarget(1, wait_for_hand="sometimes")


def test_augment_renders_on_two_workers_the_frames_robosuite_recorded(tmp_path, capsys):
    out = tmp_path / "rendered.hdf5"
    cam = "robot0_eye_in_hand"  # it does not see the floor, whose texture MuJoCo 4 lays out anew
    args = ["augment", str(FILES["panda"]), "--out", str(out), "--causal", "1", "--render", cam]
    # Without reflections: the wrist camera sees no reflective floor, so its frames are still robosuite's.
    assert main([*args, "--workers", "2", "--no-reflections", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["rendered"] == {"cameras": [cam], "size": 84, "reflections": False}
    source = read_robomimic(FILES["panda"])
    back = read_robomimic(out)
    assert len(back) == len(source) + summary["causal"]["counterfactuals"]
    # The sources come first, in order: each frame rendered by a worker is robosuite's own (its raw frames
    # are upside down), and every demo has one frame a state.
    for mine, theirs in zip(list(back)[: len(source)], source, strict=True):
        frames = np.asarray(mine.obs[f"{cam}_image"], dtype=np.float64)
        assert frames.shape == (len(theirs), 84, 84, 3)
        recorded = np.asarray(theirs.obs[f"{cam}_image"], dtype=np.float64)[:, ::-1]
        assert np.abs(frames - recorded).mean() < 0.05
    for e in back:
        assert np.asarray(e.obs[f"{cam}_image"]).shape[0] == len(e)
