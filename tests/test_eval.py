"""The policy harness: training lowers the loss and resumes exactly, checkpoints load without unpickling,
`rocoda eval` runs seeded rollouts in the task the data came from, and user errors are one line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from rocoda_torch.cli import main
from rocoda_torch.eval import ACTPolicy, TemporalEnsembler, TrainConfig
from rocoda_torch.eval.config import ConfigError, build_pipeline, load_config
from rocoda_torch.eval.rollout import ROLLOUT_STREAM, run_rollouts
from rocoda_torch.eval.train import build_dataset, load_checkpoint, policy_from_checkpoint, train
from rocoda_torch.sim.record import episode_rng
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.transforms import ResizeCrop


def small_config(tmp_path, **overrides) -> TrainConfig:
    data = {
        "source": {"task": "pick_place", "num_demos": 3, "seed": 0},
        "pipeline": [],
        "cameras": [],
        "policy": {"name": "act", "chunk": 8, "d_model": 32, "ff_dim": 64, "heads": 2, "enc_layers": 1},
        "steps": 40,
        "batch_size": 16,
        "lr": 1e-3,
        "lr_schedule": "constant",
        "num_workers": 0,
        "num_build_workers": 0,
        "checkpoint_every": 20,
        "cache_dir": str(tmp_path.parent / "eval_cache"),
    }
    data.update(overrides)
    return TrainConfig.from_dict(data, where="test")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A low-dim ACT trained 40 steps on three pick_place demos (a few seconds)."""
    root = tmp_path_factory.mktemp("trained")
    run = root / "run"
    summary = train(small_config(root), run, progress=False)
    return run, summary


def test_training_lowers_the_loss_and_writes_checkpoints(trained):
    run, summary = trained
    assert summary["steps"] == 40
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [40]
    assert summary["final_loss"] < 0.6 * float(np.mean(summary["first_losses"]))
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["step_0000020.pt", "step_0000040.pt"]


def test_checkpoint_holds_only_tensors_and_plain_values(trained):
    run, _ = trained
    path = run / "checkpoints" / "step_0000040.pt"
    raw = torch.load(path, weights_only=True)  # refuses anything that would need unpickling code

    def plain(x) -> bool:
        if isinstance(x, dict):
            return all(isinstance(k, (str, int)) and plain(v) for k, v in x.items())
        if isinstance(x, (list, tuple)):
            return all(plain(v) for v in x)
        return x is None or isinstance(x, (torch.Tensor, str, int, float, bool))

    assert plain(raw)
    assert json.loads(raw["train_config"])["steps"] == 40
    ckpt = load_checkpoint(path)
    policy = policy_from_checkpoint(ckpt)
    assert isinstance(policy, ACTPolicy)
    # The rebuilt policy predicts in the dataset's action units from a plain observation batch.
    obs = {"obs": {k: torch.zeros(2, 1, d) for k, d in ckpt["policy_config"]["obs_dims"].items()}}
    chunk = policy.predict_chunk(obs)
    assert chunk.shape == (2, 8, 7) and torch.isfinite(chunk).all()


def test_a_run_stopped_and_resumed_equals_the_uninterrupted_run(tmp_path, trained):
    run, _ = trained
    resumed = tmp_path / "resumed"
    cfg = small_config(run.parent)  # the same config (and data cache) as the fixture's run
    first = train(cfg, resumed, progress=False, stop_after=20)
    assert first["steps"] == 20 and not (resumed / "summary.json").exists()
    train(cfg, resumed, progress=False)
    a = torch.load(run / "checkpoints" / "step_0000040.pt", weights_only=True)["model"]
    b = torch.load(resumed / "checkpoints" / "step_0000040.pt", weights_only=True)["model"]
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (resumed / "summary.json").exists()
    # Entered again once finished (the command rerun), the run trains nothing and keeps its summary.
    again = train(cfg, resumed, progress=False)
    assert again == json.loads((resumed / "summary.json").read_text())
    assert np.isfinite(again["final_loss"]) and np.isfinite(again["train_steps_per_s"])
    # Killed between its last checkpoint and its summary: the summary is written from the log.
    (resumed / "summary.json").unlink()
    late = train(cfg, resumed, progress=False)
    last = json.loads((resumed / "train_log.jsonl").read_text().splitlines()[-1])
    assert late["steps"] == 40 and late["final_loss"] == pytest.approx(last["loss"])
    assert (resumed / "summary.json").exists()


def test_a_run_folder_of_another_config_is_refused(tmp_path, trained):
    run, _ = trained
    other = small_config(run.parent, steps=41)
    with pytest.raises(ConfigError, match="different config"):
        train(other, run, progress=False)


def test_a_run_folder_written_before_a_config_key_existed_resumes(tmp_path, trained):
    import shutil

    run, _ = trained
    old = tmp_path / "old_run"
    shutil.copytree(run, old)
    stored = json.loads((old / "config.json").read_text())
    del stored["frame_cache"]  # a key added since: its default is what the old run did
    (old / "config.json").write_text(json.dumps(stored))
    summary = train(small_config(run.parent), old, progress=False)
    assert summary["steps"] == 40


def test_data_seed_holds_the_datasets_draws_while_the_training_seed_changes(tmp_path, trained):
    """`data_seed` seeds what the Dataset draws (here ProprioNoise's noise); `seed` alone seeds both."""
    noise = [{"name": "ProprioNoise", "std": 0.05}]
    root = trained[0].parent
    draws = {}
    for name, overrides in {
        "seed0": {"seed": 0},
        "seed1_data0": {"seed": 1, "data_seed": 0},
        "seed1": {"seed": 1},
    }.items():
        ds = build_dataset(small_config(root, pipeline=noise, **overrides), progress=False)
        draws[name] = np.asarray(ds[7]["obs"]["robot0_eef_pos"])
    clean = np.asarray(build_dataset(small_config(root), progress=False)[7]["obs"]["robot0_eef_pos"])
    assert not np.allclose(draws["seed0"], clean)  # the noise is there
    np.testing.assert_array_equal(draws["seed1_data0"], draws["seed0"])
    assert not np.allclose(draws["seed1"], draws["seed0"])
    # A data_seed equal to the seed is the default: the same config (and run folder) as none given.
    assert small_config(root, seed=2, data_seed=2).to_dict() == small_config(root, seed=2).to_dict()
    assert small_config(root, seed=1, data_seed=0).to_dict()["data_seed"] == 0
    with pytest.raises(ConfigError, match="test: 'data_seed' must be an integer, got 'zero'"):
        small_config(root, data_seed="zero")


def test_a_run_writes_the_lead_its_counterfactuals_are_drawn_with(tmp_path):
    """An episode-mode CausalResample given no lead is drawn with the chunk's less one (as a Dataset
    draws it), and the run folder and checkpoint write it out; a config stored before leads existed,
    without one, was drawn without one: read so, and not resumed on other data."""
    from rocoda_torch.causal.output import REACH_KEY
    from rocoda_torch.eval.train import build_dataset, checkpoints, trained_config

    cfg = small_config(tmp_path, pipeline=[{"name": "CausalResample", "num_per_episode": 1}], steps=2)
    run = tmp_path / "run"
    train(cfg, run, progress=False)
    assert json.loads((run / "config.json").read_text())["pipeline"][0]["lead"] == 7  # chunk 8
    ckpt = load_checkpoint(checkpoints(run)[-1])
    assert ckpt["train_config"]["pipeline"][0]["lead"] == 7
    made = [e for e in build_dataset(trained_config(ckpt), progress=False).episodes if REACH_KEY in e.extras]
    assert len(made) == 3  # one counterfactual of each demo, drawn with the lead
    old = {**ckpt, "train_config": {**ckpt["train_config"], "pipeline": [{"name": "CausalResample"}]}}
    assert trained_config(old).pipeline[0]["lead"] == 0
    stored = json.loads((run / "config.json").read_text())
    del stored["pipeline"][0]["lead"]
    (run / "config.json").write_text(json.dumps(stored))
    with pytest.raises(ConfigError, match="different config"):
        train(cfg, run, progress=False)


def test_eval_command_reports_a_success_rate_and_the_same_seed_gives_the_same_result(trained, capsys):
    run, _ = trained
    ckpt = str(run / "checkpoints" / "step_0000040.pt")
    outs = []
    for _ in range(2):
        assert (
            main(
                ["eval", ckpt, "--rollouts", "3", "--batch", "3", "--horizon", "60", "--quiet", "--seed", "5"]
            )
            == 0
        )
        out = capsys.readouterr().out
        assert "RESULT success_rate=" in out
        outs.append(json.loads((run / "eval_in_distribution_seed5.json").read_text()))
    for o in outs:
        o.pop("rollout_steps_per_s")
    assert outs[0] == outs[1]
    assert outs[0]["rollouts"] == 3 and 0.0 <= outs[0]["success_rate"] <= 1.0
    assert set(outs[0]["signal_rates"]) == {"grasp", "place"}


def test_eval_without_ensembling_writes_its_own_files_and_refuses_options_that_do_not_go_together(
    trained, capsys
):
    run, _ = trained
    ckpt = str(run / "checkpoints" / "step_0000040.pt")
    base = ["eval", ckpt, "--rollouts", "2", "--batch", "2", "--horizon", "20", "--quiet", "--seed", "7"]
    assert main([*base, "--no-ensemble", "--query-every", "2"]) == 0
    assert "RESULT success_rate=" in capsys.readouterr().out
    summary = json.loads((run / "eval_in_distribution_seed7_every2.json").read_text())
    assert summary["execution"] == {"temporal_ensemble": False, "query_every": 2}
    assert not (run / "eval_in_distribution_seed7.json").exists()  # the default evaluation's name is kept
    assert main([*base, "--ensemble-k", "0.5"]) == 0
    capsys.readouterr()
    assert json.loads((run / "eval_in_distribution_seed7_k0.5.json").read_text())["execution"] == {
        "temporal_ensemble": True,
        "ensemble_k": 0.5,
    }
    assert main([*base, "--query-every", "2"]) != 0
    assert "--query-every" in capsys.readouterr().err
    assert main([*base, "--no-ensemble", "--ensemble-k", "0.5"]) != 0
    assert "does not go with --no-ensemble" in capsys.readouterr().err
    assert main([*base, "--no-ensemble", "--query-every", "9"]) != 0  # the chunk is 8
    err = capsys.readouterr().err
    assert "step_0000040.pt" in err and "chunk (8), got 9" in err


# The rollouts of the policies below: pick_place in its default scene, low-dim.
PICK_PLACE = {"task": "pick_place", "task_config": {}, "action_kind": "delta_eef", "image_size": (64, 64)}


class StillPolicy(ACTPolicy):
    """Holds the arm where it is with the gripper open: can never succeed."""

    def predict_chunk(self, obs):
        b = next(iter(obs["obs"].values())).shape[0]
        actions = torch.zeros(b, self.chunk, self.action_dim)
        actions[..., -1] = -1.0
        return actions


def test_rollouts_score_a_policy_that_does_nothing_as_failing_at_the_horizon():
    policy = StillPolicy(obs_keys=["robot0_eef_pos"], obs_dims={"robot0_eef_pos": 3}, action_dim=7, chunk=4)
    results = run_rollouts(
        policy,
        **PICK_PLACE,
        num_rollouts=2,
        horizon=30,
        batch=2,
    )
    assert results.success == [False, False]
    assert results.steps == [30, 30]
    assert results.env_steps == 60
    assert results.signals == {"grasp": [False, False], "place": [False, False]}


class CountingPolicy(StillPolicy):
    """StillPolicy that counts how often it is asked for a chunk."""

    calls = 0

    def predict_chunk(self, obs):
        self.calls += 1
        return super().predict_chunk(obs)


def counting_policy() -> CountingPolicy:
    return CountingPolicy(obs_keys=["robot0_eef_pos"], obs_dims={"robot0_eef_pos": 3}, action_dim=7, chunk=4)


@pytest.mark.parametrize(
    ("execution", "queries", "recorded"),
    [
        ({}, 12, {"temporal_ensemble": True, "ensemble_k": 0.01}),
        ({"ensemble_k": -0.2}, 12, {"temporal_ensemble": True, "ensemble_k": -0.2}),
        ({"temporal_ensemble": False}, 3, {"temporal_ensemble": False, "query_every": 4}),
        ({"temporal_ensemble": False, "query_every": 1}, 12, {"temporal_ensemble": False, "query_every": 1}),
        ({"temporal_ensemble": False, "query_every": 3}, 4, {"temporal_ensemble": False, "query_every": 3}),
    ],
)
def test_the_policy_is_queried_as_the_execution_says_and_the_summary_says_how(execution, queries, recorded):
    policy = counting_policy()
    results = run_rollouts(
        policy,
        **PICK_PLACE,
        num_rollouts=2,
        horizon=12,
        batch=2,
        **execution,
    )
    assert policy.calls == queries  # one batch of two rollouts, 12 steps
    assert results.summary()["execution"] == recorded


@pytest.mark.parametrize(
    ("execution", "message"),
    [
        ({"temporal_ensemble": False, "query_every": 5}, r"from 1 to the policy's chunk \(4\), got 5"),
        ({"temporal_ensemble": False, "query_every": 0}, r"from 1 to the policy's chunk \(4\), got 0"),
        ({"ensemble_k": math.nan}, "ensemble_k must be a finite number, got nan"),
    ],
)
def test_an_execution_that_cannot_run_is_refused_before_any_rollout(execution, message):
    policy = counting_policy()
    with pytest.raises(ValueError, match=message):
        run_rollouts(
            policy,
            **PICK_PLACE,
            num_rollouts=1,
            horizon=5,
            **execution,
        )
    assert policy.calls == 0


def test_on_step_sees_every_step_of_every_rollout_and_changes_nothing():
    policy = StillPolicy(obs_keys=["robot0_eef_pos"], obs_dims={"robot0_eef_pos": 3}, action_dim=7, chunk=4)
    seen: list[tuple[int, int, float]] = []

    def watch(rollout, t, env):
        seen.append((rollout, t, float(env.scene.object_pose_matrix(env.task.objects[0])[0, 3])))

    kwargs = {
        "task": "pick_place",
        "task_config": {},
        "action_kind": "delta_eef",
        "image_size": (64, 64),
        "horizon": 12,
    }
    watched = run_rollouts(policy, num_rollouts=3, batch=2, on_step=watch, **kwargs)
    plain = run_rollouts(policy, num_rollouts=3, batch=2, **kwargs)
    assert sorted((r, t) for r, t, _ in seen) == [(r, t) for r in range(3) for t in range(12)]
    assert watched.env_steps == len(seen) == 36
    assert watched.signals == plain.signals and watched.steps == plain.steps
    # each rollout starts from its own scene: the target's x differs between rollouts at their first step
    firsts = {r: x for r, t, x in seen if t == 0}
    assert len({round(x, 6) for x in firsts.values()}) == 3


def test_rollout_scenes_are_not_the_training_scenes():
    """Rollouts draw initial scenes on their own stream: none equals an expert demo's start."""
    env = TaskEnv(make_task("pick_place"))
    train_starts = [env.reset(episode_rng(0, i)) for i in range(20)]
    eval_starts = [env.reset(np.random.default_rng([0, i, ROLLOUT_STREAM])) for i in range(20)]
    gaps = [np.abs(a - b).max() for a in train_starts for b in eval_starts]
    assert min(gaps) > 1e-3


def test_quaternion_observations_get_one_sign():
    from rocoda_torch.eval.policy import Normalizer

    n = Normalizer(
        ["robot0_eef_quat", "robot0_eef_pos"], {"robot0_eef_quat": 4, "robot0_eef_pos": 3, "actions": 2}
    )
    stats = {
        "robot0_eef_quat": {
            "mean": torch.zeros(4),
            "std": torch.ones(4),
            "min": -torch.tensor([1.0, 0.2, 0.1, 0.05]),
            "max": torch.tensor([1.0, 0.2, 0.1, 0.05]),
        },
        "robot0_eef_pos": {
            "mean": torch.ones(3),
            "std": 2 * torch.ones(3),
            "min": torch.zeros(3),
            "max": torch.ones(3),
        },
        "actions": {
            "mean": torch.zeros(2),
            "std": torch.ones(2),
            "min": torch.zeros(2),
            "max": torch.ones(2),
        },
    }
    n.fit(stats)
    q = torch.tensor([[0.99, 0.1, 0.0, 0.02], [-0.99, -0.1, 0.0, -0.02]])  # one rotation, two signs
    out = n.normalize("robot0_eef_quat", q)
    assert torch.equal(out[0], out[1]) and torch.equal(out[0], q[0])
    assert torch.allclose(
        n.normalize("robot0_eef_pos", torch.tensor([3.0, 1.0, -1.0])), torch.tensor([1.0, 0.0, -1.0])
    )


def test_temporal_ensembling_weights_the_oldest_prediction_most():
    ens = TemporalEnsembler(chunk=3, k=0.5)
    first = torch.tensor([[[1.0], [2.0], [3.0]]])
    second = torch.tensor([[[10.0], [20.0], [30.0]]])
    assert ens(first).item() == pytest.approx(1.0)
    # step 1: the first prediction's entry 1 (2.0, weight 1) and the second's entry 0 (10.0, weight e^-0.5)
    w = math.exp(-0.5)
    assert ens(second).item() == pytest.approx((2.0 + w * 10.0) / (1 + w))


def test_resize_crop_evaluates_on_the_centred_mean_crop():
    crop = ResizeCrop(scale=(0.64, 0.64))  # a 0.8 x 0.8 box, always
    image = torch.zeros(1, 3, 20, 20)
    image[..., 2:18, 2:18] = 1.0  # the centred 16 x 16 box
    out = crop.eval_image("agentview", image)
    assert out.shape == image.shape
    assert torch.allclose(out, torch.ones_like(out), atol=1e-6)
    assert torch.equal(ResizeCrop(cameras=["other"]).eval_image("agentview", image), image)


def test_config_errors_name_the_file_and_key(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"source": {"task": "pick_place"}, "stepz": 3}))
    with pytest.raises(ConfigError, match=r"bad\.json: unknown key 'stepz'"):
        load_config(path)
    path.write_text(json.dumps({"source": {"task": "nope"}}))
    with pytest.raises(ConfigError, match="source task 'nope' is not a built-in task"):
        load_config(path)
    path.write_text(json.dumps({"source": {"file": "missing.hdf5"}, "steps": 0}))
    with pytest.raises(ConfigError, match="'steps' must be a positive integer"):
        load_config(path)
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not a valid JSON file"):
        load_config(path)
    online = {"name": "CausalResample", "mode": "online"}
    path.write_text(json.dumps({"source": {"task": "pick_place"}, "pipeline": [online], "frame_cache": True}))
    with pytest.raises(ConfigError, match=r"bad\.json: 'frame_cache' cannot serve an online CausalResample"):
        load_config(path)
    bad_donors = {"name": "CausalResample", "donors_per_source": 0}
    path.write_text(json.dumps({"source": {"task": "pick_place"}, "pipeline": [bad_donors]}))
    with pytest.raises(
        ConfigError, match=r"bad\.json: pipeline entry CausalResample: donors_per_source must"
    ):
        build_pipeline(load_config(path))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "/nonexistent/config.json", "--out", "/tmp/x"], "no such config file"),
        (["eval", "/nonexistent/ckpt.pt"], "no such checkpoint"),
        (["eval", "__file__", "--rollouts", "1"], "not a rocoda policy checkpoint"),
    ],
)
def test_cli_user_errors_are_one_line_with_status_2(argv, message, capsys):
    argv = [__file__ if a == "__file__" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err and err.startswith("rocoda: error:")


def test_a_device_string_that_is_no_device_names_the_key(tmp_path):
    path = tmp_path / "gpu.json"
    path.write_text(json.dumps({"source": {"task": "pick_place"}, "device": "gpu0"}))
    with pytest.raises(ConfigError, match=r"gpu\.json: 'device': 'gpu0' is not a torch device"):
        load_config(path)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_a_gpu_that_is_not_there_is_refused_before_any_work(tmp_path, trained, capsys):
    # A config written for a GPU reads anywhere; training it on a CPU-only machine stops before the
    # dataset is built (nothing is written, no run folder) with one line that says why.
    path = tmp_path / "gpu.json"
    cfg = small_config(tmp_path, device="cuda", cache_dir=str(tmp_path / "untouched_cache"))
    path.write_text(json.dumps(cfg.to_dict()))
    assert load_config(path).device == "cuda"
    status = main(["train", str(path), "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert status == 2 and err.count("\n") == 0
    assert f"{path}: 'device': device 'cuda' cannot be used" in err and "use 'cpu'" in err
    assert not (tmp_path / "run").exists() and not (tmp_path / "untouched_cache").exists()
    # The flag overrides the config, and is named when it is the one at fault.
    status = main(["train", str(path), "--out", str(tmp_path / "run"), "--device", "cuda:3", "--quiet"])
    assert status == 2 and "--device: device 'cuda:3' cannot be used" in capsys.readouterr().err
    run, _ = trained
    ckpt = run / "checkpoints" / "step_0000040.pt"
    before = sorted(p.name for p in run.iterdir())
    assert main(["eval", str(ckpt), "--device", "cuda", "--rollouts", "1", "--quiet"]) == 2
    assert "--device: device 'cuda' cannot be used" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == before


def test_an_ood_variant_of_a_task_without_it_is_a_one_line_error(tmp_path, capsys, trained):
    run, _ = trained
    ckpt = load_checkpoint(run / "checkpoints" / "step_0000040.pt")
    assert ckpt["data"]["task"] == "pick_place"
    cfg = small_config(tmp_path, source={"task": "stack_three", "num_demos": 2, "seed": 0}, steps=1)
    train(cfg, tmp_path / "stack", progress=False)
    status = main(["eval", str(tmp_path / "stack/checkpoints/step_0000001.pt"), "--variant", "ood_texture"])
    assert status == 2
    assert "exists for pick_place only" in capsys.readouterr().err


def test_an_image_policy_trains_through_a_dataloader_with_workers(tmp_path):
    cfg = small_config(
        tmp_path,
        cameras=["agentview"],
        image_size=32,
        pipeline=[{"name": "ResizeCrop"}, {"name": "ColorJitter", "for_task": True}],
        steps=4,
        batch_size=8,
        num_workers=1,
        checkpoint_every=4,
    )
    summary = train(cfg, tmp_path / "img", progress=False)
    assert summary["steps"] == 4 and math.isfinite(summary["final_loss"])
    dataset = build_dataset(cfg, progress=False)
    assert dataset.cameras == ("agentview",)
    results = run_rollouts(
        policy_from_checkpoint(load_checkpoint(summary["checkpoint"])),
        task="pick_place",
        task_config={},
        action_kind="delta_eef",
        image_size=(32, 32),
        num_rollouts=1,
        horizon=5,
        batch=1,
    )
    assert len(results.frames) == 5 and results.frames[0].shape == (32, 32, 3)


def test_keypoint_backbone_reads_the_position_of_each_maps_peak():
    """The spatial softmax's coordinates: x runs along columns, y along rows, -1 at the left / top edge."""
    from rocoda_torch.eval.act import KeypointBackbone

    backbone = KeypointBackbone(d_model=8, keypoints=3)
    backbone.net = torch.nn.Identity()  # the maps are the input itself (after the fixed normalisation)
    maps = torch.full((1, 3, 9, 17), 0.5)
    peaks = [(0, 0), (4, 8), (8, 12)]  # (row, column) of each map's peak
    for k, (r, c) in enumerate(peaks):
        maps[0, k, r, c] = 100.0
    xy = backbone.keypoints(maps)[0]
    expected = [(-1 + 2 * c / 16, -1 + 2 * r / 8) for r, c in peaks]
    assert torch.allclose(xy, torch.tensor(expected), atol=1e-4)


def test_a_keypoint_image_policy_trains_on_a_frame_cache_and_acts(tmp_path):
    cfg = small_config(
        tmp_path,
        cameras=["agentview", "robot0_eye_in_hand"],
        image_size=32,
        policy={"name": "act", "chunk": 8, "d_model": 32, "ff_dim": 64, "heads": 2, "backbone": "keypoints"},
        steps=4,
        batch_size=8,
        num_workers=1,
        checkpoint_every=4,
        frame_cache=True,
    )
    summary = train(cfg, tmp_path / "kp", progress=False)
    assert summary["steps"] == 4 and math.isfinite(summary["final_loss"])
    dataset = build_dataset(cfg, progress=False)
    assert dataset.frame_paths is not None and all(p.is_file() for p in dataset.frame_paths.values())
    ckpt = load_checkpoint(summary["checkpoint"])
    assert ckpt["policy_config"]["backbone"] == "keypoints"
    policy = policy_from_checkpoint(ckpt)
    item = dataset.canonical_items([0, 1])
    obs = {
        "obs": {k: torch.stack([it["obs"][k] for it in item]) for k in policy.obs_keys},
        "images": {c: torch.stack([it["images"][c] for it in item]) for c in policy.cameras},
    }
    assert policy.predict_chunk(obs).shape == (2, 8, 7)


def test_per_camera_keypoint_tokens_give_one_token_a_camera_and_train_the_backbone():
    """`keypoint_tokens="per_camera"`: the encoder sees [z, one token per key, one per camera], and the loss
    reaches the convolutions through the flattened keypoints."""
    keys = {"robot0_eef_pos": 3, "robot0_gripper_qpos": 2}
    cams = ["agentview", "robot0_eye_in_hand"]
    policy = ACTPolicy(
        obs_keys=list(keys),
        obs_dims=keys,
        action_dim=7,
        cameras=cams,
        image_size=(32, 32),
        chunk=4,
        d_model=32,
        ff_dim=64,
        heads=2,
        backbone="keypoints",
        keypoints=5,
        keypoint_tokens="per_camera",
    )
    gen = torch.Generator().manual_seed(0)
    b = 3
    batch = {
        "obs": {k: torch.randn(b, 1, d, generator=gen) for k, d in keys.items()},
        "images": {c: torch.rand(b, 1, 3, 32, 32, generator=gen) for c in cams},
        "actions": torch.randn(b, 4, 7, generator=gen),
        "action_is_pad": torch.zeros(b, 4, dtype=torch.bool),
    }
    context = policy._context(batch, torch.zeros(b, policy.latent_dim))
    assert context.shape == (b, 1 + len(keys) + len(cams), 32)
    loss, _ = policy.compute_loss(batch)
    loss.backward()
    first_conv = policy.backbone.net[0].weight
    assert first_conv.grad is not None and float(first_conv.grad.abs().sum()) > 0
    assert policy.predict_chunk(batch).shape == (b, 4, 7)
    with pytest.raises(ValueError, match="keypoint tokens must be one of"):
        ACTPolicy(
            obs_keys=["a"],
            obs_dims={"a": 3},
            action_dim=7,
            cameras=["c"],
            backbone="keypoints",
            keypoint_tokens="per_pixel",
        )


def test_an_unknown_backbone_is_refused():
    with pytest.raises(ValueError, match="backbone must be one of"):
        ACTPolicy(obs_keys=["a"], obs_dims={"a": 3}, action_dim=7, cameras=["c"], backbone="resnet")


def test_object_offsets_token_holds_each_object_minus_the_gripper_as_the_simulator_places_them(tmp_path):
    """`"object_offsets": true`: the policy's extra token is, for every object, its centre minus the
    gripper's, read here from the physics at a recorded state (not from the observation it is computed
    from); the policy trains and acts with it, and the checkpoint rebuilds it."""
    from rocoda_torch.eval.act import OFFSETS_KEY, object_offsets

    policy = {"name": "act", "chunk": 8, "d_model": 32, "ff_dim": 64, "heads": 2, "enc_layers": 1}
    cfg = small_config(tmp_path, policy={**policy, "object_offsets": True})
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["final_loss"] < 0.6 * float(np.mean(summary["first_losses"]))
    ckpt = load_checkpoint(summary["checkpoint"])
    pairs = ckpt["policy_config"]["object_offsets"]
    env = TaskEnv(make_task("pick_place"))
    assert [k for k, _ in pairs] == ["robot0_eef_pos"] * len(env.objects)
    episode = build_dataset(cfg, progress=False).episodes[0]
    t = len(episode) // 2
    env.set_state(episode.states[t])
    gripper = env.scene.eef_pose_matrix("robot0")[:3, 3]
    physical = np.concatenate([env.scene.object_pose_matrix(o)[:3, 3] - gripper for o in env.objects])
    obs = {k: np.asarray(v[t]) for k, v in episode.obs.items()}
    assert np.allclose(object_offsets(obs, [tuple(p) for p in pairs]), physical, atol=1e-6)
    # the token's statistics are those of the offsets, not of the absolute positions
    std = ckpt["model"][f"normalizer.std__{OFFSETS_KEY}"]
    assert std.shape == (3 * len(env.objects),) and torch.all(std > 0)
    rebuilt = policy_from_checkpoint(ckpt)
    assert rebuilt.object_offsets == [tuple(p) for p in pairs]
    batch = {"obs": {k: torch.as_tensor(v[None, None], dtype=torch.float32) for k, v in obs.items()}}
    assert rebuilt.predict_chunk(batch).shape == (1, 8, 7)


def test_object_frames_token_holds_the_gripper_and_each_object_in_every_objects_frame(tmp_path):
    """`"object_frames": true`: the policy's extra token is, for every object's frame, the gripper and each
    other object in that frame, read here from the physics' pose matrices at a recorded state where the
    objects are turned (not from the observation it is computed from); trained with both derived tokens,
    the checkpoint rebuilds them."""
    from rocoda_torch.eval.act import FRAMES_KEY, object_frames

    policy = {"name": "act", "chunk": 8, "d_model": 32, "ff_dim": 64, "heads": 2, "enc_layers": 1}
    cfg = small_config(tmp_path, policy={**policy, "object_offsets": True, "object_frames": True})
    summary = train(cfg, tmp_path / "run", progress=False)
    ckpt = load_checkpoint(summary["checkpoint"])
    pairs = [tuple(p) for p in ckpt["policy_config"]["object_frames"]]
    env = TaskEnv(make_task("pick_place"))
    n = len(env.objects)
    assert len(pairs) == n * n  # per frame: the gripper and the n - 1 other objects
    episode = build_dataset(cfg, progress=False).episodes[0]
    t = len(episode) // 2
    env.set_state(episode.states[t])
    gripper = env.scene.eef_pose_matrix("robot0")[:3, 3]
    physical, turned = [], []
    for frame in env.objects:
        T = env.scene.object_pose_matrix(frame)
        turned.append(abs(T[0, 1]) > 0.05)
        points = [gripper] + [env.scene.object_pose_matrix(o)[:3, 3] for o in env.objects if o != frame]
        physical += [T[:3, :3].T @ (p - T[:3, 3]) for p in points]
    assert sum(turned) >= 2  # frames turned about z: frames that are only shifted would prove little
    obs = {k: np.asarray(v[t]) for k, v in episode.obs.items()}
    assert np.allclose(object_frames(obs, pairs), np.concatenate(physical), atol=1e-6)
    torch_obs = {k: torch.as_tensor(v) for k, v in obs.items()}
    assert np.allclose(object_frames(torch_obs, pairs).numpy(), np.concatenate(physical), atol=1e-6)
    std = ckpt["model"][f"normalizer.std__{FRAMES_KEY}"]
    assert std.shape == (3 * n * n,) and torch.all(std > 0)
    rebuilt = policy_from_checkpoint(ckpt)
    assert rebuilt.object_frames == pairs and len(rebuilt.token_keys) == len(cfg_keys(ckpt)) + 2
    batch = {"obs": {k: torch.as_tensor(v[None, None], dtype=torch.float32) for k, v in obs.items()}}
    assert rebuilt.predict_chunk(batch).shape == (1, 8, 7)


def cfg_keys(ckpt) -> list[str]:
    return ckpt["policy_config"]["obs_keys"]


def test_object_offsets_refuse_an_object_key_of_another_layout(tmp_path):
    """A file whose `object` observation is not the simulator's pose layout (robosuite's holds other
    observables) is refused, naming the demo, rather than read at the wrong columns."""
    from rocoda_torch.io.robomimic import read_robomimic, write_robomimic

    source = tmp_path / "source.hdf5"
    plain = small_config(tmp_path)
    from rocoda_torch.eval.train import source_file

    episodes = read_robomimic(source_file(plain, progress=False))
    for e in episodes:
        e.obs["object"] = np.asarray(e.obs["object"])[:, 3:]  # positions dropped: another layout
    write_robomimic(episodes, source)
    policy = {"name": "act", "chunk": 8, "d_model": 32, "ff_dim": 64, "heads": 2, "enc_layers": 1}
    cfg = small_config(tmp_path, source={"file": str(source)}, policy={**policy, "object_offsets": True})
    with pytest.raises(ConfigError, match=r"object_offsets: demo 'demo_0' of .*source\.hdf5.*'object'"):
        train(cfg, tmp_path / "run", progress=False)
    keys = ["robot0_eef_pos", "robot0_gripper_qpos"]
    cfg = small_config(tmp_path, obs_keys=keys, policy={**policy, "object_offsets": True})
    with pytest.raises(ConfigError, match=r"object_offsets needs the obs keys \['object'\]"):
        train(cfg, tmp_path / "run2", progress=False)
