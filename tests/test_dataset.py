"""AugmentedDemoDataset end to end: cache, windows, worker rendering, layouts, determinism."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from rocoda_torch.datasets import AugmentedDemoDataset
from rocoda_torch.io import DatasetError, write_robomimic
from rocoda_torch.sim.boundary import make_env
from rocoda_torch.sim.frames import chunk_episodes
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample, ColorJitter, ProprioNoise, ResizeCrop, SE3Retarget

SIZE = 32


@pytest.fixture(scope="module")
def demos():
    episodes, _ = collect_expert_demos("stack_three", 4, seed=0, cameras=())
    return episodes


def pipeline(num: int = 4):
    return [
        SE3Retarget(num),
        CausalResample(num_per_episode=1),
        CausalResample(mode="online"),
        ResizeCrop(),
        ColorJitter.for_task("stack_three"),  # colour is causal in stack_three: off
        ProprioNoise(0.01),
    ]


@pytest.fixture(scope="module")
def built(demos, tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    ds = AugmentedDemoDataset(
        demos,
        pipeline(),
        cameras=["agentview"],
        image_size=SIZE,
        obs_horizon=2,
        action_horizon=4,
        cache_dir=cache,
        progress=False,
    )
    return ds, cache


def test_build_runs_stages_in_order_and_caches(built, demos):
    ds, _ = built
    # 4 generated demos, plus one counterfactual of each (CausalResample keeps its sources).
    assert len(ds.episodes) == 8
    assert sum(e.provenance.augmentation == "SE3Retarget" for e in ds.episodes) == 4
    assert sum(e.provenance.augmentation == "CausalResample" for e in ds.episodes) == 4
    assert ds.cache.complete and (ds.cache.dir / "stage_0.hdf5").exists()
    assert len(ds) == sum(len(e) for e in ds.episodes)
    assert all(np.ndim(v) == 2 for e in ds.episodes for v in e.obs.values())  # states, no frames, cached


def test_second_construction_reuses_and_a_changed_config_rebuilds(built, demos, monkeypatch):
    ds, cache = built

    def refuse(*args, **kwargs):
        raise AssertionError("the cached stage was generated again")

    monkeypatch.setattr(SE3Retarget, "generate", refuse)
    monkeypatch.setattr(CausalResample, "generate", refuse)
    kw = {"cameras": ["agentview"], "image_size": SIZE, "cache_dir": cache, "progress": False}
    again = AugmentedDemoDataset(demos, pipeline(), obs_horizon=2, action_horizon=4, **kw)
    assert again.cache.dir == ds.cache.dir
    for a, b in zip(again.episodes, ds.episodes, strict=True):
        assert np.array_equal(a.states, b.states)
    with pytest.raises(AssertionError, match="generated again"):
        AugmentedDemoDataset(demos, pipeline(num=3), obs_horizon=2, action_horizon=4, **kw)
    # The counterfactual episodes are drawn for the chunk length (their lead): another one, other episodes.
    with pytest.raises(AssertionError, match="generated again"):
        AugmentedDemoDataset(demos, pipeline(), obs_horizon=2, action_horizon=8, **kw)


def test_a_shorter_pipelines_cache_shares_its_stages_both_ways(built, demos, tmp_path):
    ds, _ = built  # the same episode stages, built on their own in another cache
    two = [SE3Retarget(4), CausalResample(num_per_episode=1)]
    kw = {"progress": False, "obs_horizon": 2, "action_horizon": 4}  # `built`'s chunk: the same lead
    # The MimicGen-style pipeline first: the longer one takes its SE3Retarget stage from it.
    short = AugmentedDemoDataset(demos, two[:1], cache_dir=tmp_path / "a", **kw)
    long = AugmentedDemoDataset(demos, two, cache_dir=tmp_path / "a", **kw)
    assert (long.build_log["adopted_stages"], long.build_log["built_stages"]) == ([0], [1])
    assert (long.cache.dir / "stage_0.hdf5").stat().st_ino == (short.cache.dir / "stage_0.hdf5").stat().st_ino
    assert len(long.episodes) == len(ds.episodes)
    for a, b in zip(long.episodes, ds.episodes, strict=True):
        assert a.name == b.name and np.array_equal(a.states, b.states)
        assert np.array_equal(a.actions, b.actions)
    # The longer pipeline first: the shorter one's cache is complete once it is built.
    long = AugmentedDemoDataset(demos, two, cache_dir=tmp_path / "b", **kw)
    assert long.build_log["built_stages"] == [0, 1]
    short_again = AugmentedDemoDataset(demos, two[:1], cache_dir=tmp_path / "b", **kw)
    assert short_again.build_log["built_stages"] == [] and short_again.cache.complete
    assert [e.name for e in short_again.episodes] == [e.name for e in short.episodes]
    for a, b in zip(short_again.episodes, short.episodes, strict=True):
        assert np.array_equal(a.states, b.states)


def test_an_interrupted_build_resumes_and_never_looks_complete(demos, tmp_path, monkeypatch):
    original = CausalResample.generate

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(CausalResample, "generate", killed)
    stages = [SE3Retarget(2), CausalResample(num_per_episode=1)]
    with pytest.raises(KeyboardInterrupt):
        AugmentedDemoDataset(demos, stages, cache_dir=tmp_path, progress=False)
    # Two folders: the interrupted pipeline's, and SE3Retarget(2) alone's, made whole from its stage 0.
    folders = list(tmp_path.iterdir())
    (folder,) = [f for f in folders if not (f / "manifest.json").exists()]
    assert len(folders) == 2
    assert (folder / "stage_0.hdf5").exists()
    assert not list(folder.glob("stage_1*")) and not list(folder.glob(".*partial*"))

    def refuse(*args, **kwargs):
        raise AssertionError("stage 0 ran again")

    monkeypatch.setattr(SE3Retarget, "generate", refuse)
    monkeypatch.setattr(CausalResample, "generate", original)
    ds = AugmentedDemoDataset(demos, stages, cache_dir=tmp_path, progress=False)
    assert ds.cache.complete and len(ds.episodes) == 4


def test_a_damaged_stage_file_is_rebuilt_from_the_stage_before(demos, tmp_path):
    stages = [SE3Retarget(2), CausalResample(num_per_episode=1)]
    first = AugmentedDemoDataset(demos, stages, cache_dir=tmp_path, progress=False)
    stage = first.cache.stage_file(1)
    data = stage.read_bytes()
    stage.write_bytes(data[: len(data) // 2])  # a partial copy, a full disk
    with pytest.warns(
        UserWarning, match=r"stage 1 is damaged \(\d+ bytes, the build wrote \d+\); rebuilding it"
    ):
        again = AugmentedDemoDataset(demos, stages, cache_dir=tmp_path, progress=False)
    assert again.cache.complete and again.cache._damage(1) is None  # rebuilt, and its marker matches it
    assert [e.name for e in again.episodes] == [e.name for e in first.episodes]
    for a, b in zip(first.episodes, again.episodes, strict=True):
        assert np.array_equal(np.asarray(a.states), np.asarray(b.states))
    # A same-size edit is caught by the digest.
    raw = bytearray(stage.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    stage.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match="SHA-256 differs"):
        AugmentedDemoDataset(demos, stages, cache_dir=tmp_path, progress=False)


def test_items_have_the_declared_shapes_and_pads(built):
    ds, _ = built
    item = ds.canonical_item(0)
    assert item["images"]["agentview"].shape == (2, 3, SIZE, SIZE)
    assert item["images"]["agentview"].dtype == torch.float32
    assert item["actions"].shape == (4, 7)
    assert item["obs_is_pad"].tolist() == [True, False]  # t = 0: the frame before is padding
    last = ds.index.starts[1] - 1  # the last step of episode 0: the chunk runs past its end
    assert ds.canonical_item(int(last))["action_is_pad"].tolist() == [False, True, True, True]
    assert set(ds.stats) == {"actions", *ds.obs_keys} and ds.stats["actions"]["mean"].shape == (7,)


@pytest.mark.parametrize(
    ("layout", "keys"),
    [
        ("robomimic", {"obs", "actions"}),
        ("lerobot", {"observation.state", "observation.images.agentview", "action", "action_is_pad"}),
        ("act", {"image", "qpos", "actions", "is_pad"}),
        ("diffusion_policy", {"obs", "action"}),
    ],
)
def test_dataloader_with_two_workers_in_each_layout(demos, built, layout, keys):
    _, cache = built
    ds = AugmentedDemoDataset(
        demos,
        pipeline(),
        cameras=["agentview"],
        image_size=SIZE,
        obs_horizon=2,
        action_horizon=4,
        layout=layout,
        cache_dir=cache,
        progress=False,
    )
    batch = next(
        iter(
            DataLoader(
                ds, batch_size=3, num_workers=2, shuffle=True, generator=torch.Generator().manual_seed(0)
            )
        )
    )
    assert keys <= set(batch)
    if layout == "robomimic":  # robomimic's image convention: uint8 HWC
        img = batch["obs"]["agentview_image"]
        assert img.dtype == torch.uint8 and img.shape == (3, 2, SIZE, SIZE, 3)
        assert batch["actions"].shape == (3, 4, 7)
    if layout == "lerobot":
        assert batch["observation.images.agentview"].dtype == torch.float32
        assert batch["observation.images.agentview"].shape == (3, 2, 3, SIZE, SIZE)
        assert batch["observation.state"].shape == (
            3,
            2,
            sum(ds.stats[k]["mean"].numel() for k in ds.state_keys),
        )
        assert batch["action"].shape == (3, 4, 7) and batch["action_is_pad"].dtype == torch.bool
        assert batch["index"].dtype == torch.int64
    if layout == "act":
        assert batch["image"].shape == (3, 1, 3, SIZE, SIZE) and batch["is_pad"].shape == (3, 4)


def test_same_seed_and_epoch_give_identical_batches_for_0_and_2_workers(built):
    ds, _ = built
    order = list(range(0, len(ds), max(1, len(ds) // 12)))[:12]

    def batches(workers: int) -> list[dict]:
        loader = DataLoader(torch.utils.data.Subset(ds, order), batch_size=4, num_workers=workers)
        return list(loader)

    for epoch in (0, 1):
        ds.set_epoch(epoch)
        a, b = batches(0), batches(2)
        for x, y in zip(a, b, strict=True):
            assert torch.equal(x["images"]["agentview"], y["images"]["agentview"])
            assert torch.equal(x["obs"]["object"], y["obs"]["object"])
            assert torch.equal(x["obs"]["robot0_eef_pos"], y["obs"]["robot0_eef_pos"])
    ds.set_epoch(0)
    first = ds.canonical_item(order[3])
    ds.set_epoch(1)
    second = ds.canonical_item(order[3])
    ds.set_epoch(0)
    assert not torch.equal(first["obs"]["robot0_eef_pos"], second["obs"]["robot0_eef_pos"])  # new noise
    assert torch.equal(first["actions"], second["actions"])  # actions are never augmented


def test_online_counterfactuals_move_objects_and_keep_the_arm(built):
    ds, _ = built
    moved = 0
    for i in range(0, len(ds), 25):
        item = ds.canonical_item(i)
        w = ds.index.window(i)
        ep = ds.episodes[w.episode]
        cached = torch.as_tensor(np.asarray(ep.obs["object"])[w.obs_frames], dtype=torch.float32)
        moved += not torch.allclose(item["obs"]["object"], cached)
        joints = torch.as_tensor(np.asarray(ep.obs["robot0_joint_pos"])[w.obs_frames], dtype=torch.float32)
        assert torch.allclose(item["obs"]["robot0_joint_pos"], joints, atol=0.1)  # noise only, std 0.01
    assert moved > 0


def test_bad_keys_are_reported_before_the_stages_run(demos, tmp_path, monkeypatch):
    def must_not_run(*args, **kwargs):
        raise AssertionError("an episode stage ran before the arguments were checked")

    monkeypatch.setattr(SE3Retarget, "generate", must_not_run)
    kw = {"cache_dir": tmp_path, "progress": False}
    with pytest.raises(KeyError, match="cameras \\['sidecam'\\] are not in the scene"):
        AugmentedDemoDataset(demos, [SE3Retarget(2)], cameras=["sidecam"], **kw)
    with pytest.raises(KeyError, match="episode 'demo_0' has no obs keys \\['robot9_eef_pos'\\]"):
        AugmentedDemoDataset(demos, [SE3Retarget(2)], obs_keys=["robot9_eef_pos"], **kw)
    with pytest.raises(ValueError, match="image_size must be a positive int"):
        AugmentedDemoDataset(demos, [SE3Retarget(2)], image_size=(0, 84), **kw)


def test_obs_keys_must_be_vectors_and_state_keys_among_them(demos, tmp_path):
    import dataclasses

    from rocoda_torch.episodes import EpisodeSet

    first = demos[0]
    framed = dataclasses.replace(first, obs={**first.obs, "agentview_image": np.zeros((len(first), 8, 8, 3))})
    with_frames = EpisodeSet([framed, *list(demos)[1:]], demos.meta)
    kw = {"cache_dir": tmp_path, "progress": False}
    with pytest.raises(ValueError, match=r"obs key 'agentview_image' has shape \(\d+, 8, 8, 3\)"):
        AugmentedDemoDataset(with_frames, [], obs_keys=["agentview_image"], **kw)
    with pytest.raises(KeyError, match="state_keys \\['object_pose'\\] are not among the obs keys"):
        AugmentedDemoDataset(demos, [], state_keys=["object_pose"], layout="lerobot", **kw)


def test_a_missing_source_file_is_named(tmp_path):
    with pytest.raises(DatasetError, match=r"nowhere\.hdf5"):
        AugmentedDemoDataset(tmp_path / "nowhere.hdf5", [], cache_dir=tmp_path, progress=False)


def test_frame_cache_serves_the_rendered_frames(demos, tmp_path):
    kwargs = {
        "cameras": ["agentview"],
        "image_size": SIZE,
        "obs_horizon": 3,
        "cache_dir": tmp_path,
        "progress": False,
    }
    rendered = AugmentedDemoDataset(demos, [], **kwargs)
    cached = AugmentedDemoDataset(demos, [], frame_cache=True, **kwargs)
    (path,) = cached.frame_paths.values()
    assert path.exists() and not list(tmp_path.rglob(".*partial*"))
    for i in (0, 1, 50, len(cached) - 1):  # padded windows (repeated rows) included
        assert torch.equal(
            cached.canonical_item(i)["images"]["agentview"], rendered.canonical_item(i)["images"]["agentview"]
        )
    batch = next(iter(DataLoader(cached, batch_size=4, num_workers=2)))
    assert batch["images"]["agentview"].shape == (4, 3, 3, SIZE, SIZE)
    # A second camera set over the same episodes renders only the camera it adds.
    first_render = path.stat().st_mtime_ns
    both = {**kwargs, "cameras": ["agentview", "robot0_eye_in_hand"]}
    two = AugmentedDemoDataset(demos, [], frame_cache=True, **both)
    assert two.frame_paths["agentview"] == path and path.stat().st_mtime_ns == first_render
    rendered_two = AugmentedDemoDataset(demos, [], **both)
    for i in (0, len(two) - 1):
        served, expected = two.canonical_item(i)["images"], rendered_two.canonical_item(i)["images"]
        for cam in both["cameras"]:
            assert torch.equal(served[cam], expected[cam])
    with pytest.raises(ValueError, match="frame_cache cannot be combined with an online CausalResample"):
        AugmentedDemoDataset(demos, [CausalResample(mode="online")], frame_cache=True, **kwargs)


def test_a_frame_cache_rendered_by_two_worker_processes_holds_every_state_in_order(demos, tmp_path):
    kwargs = {"cameras": ["agentview", "robot0_eye_in_hand"], "image_size": SIZE, "progress": False}
    parallel = AugmentedDemoDataset(
        demos, [], frame_cache=True, num_build_workers=2, cache_dir=tmp_path / "two", **kwargs
    )
    assert not list((tmp_path / "two").rglob(".*partial*"))
    env = make_env(demos)
    states = np.concatenate([np.asarray(e.states) for e in demos])
    for cam, path in parallel.frame_paths.items():
        with h5py.File(path, "r") as f:
            frames = f[f"frames/{cam}"][()]
        assert frames.shape == (len(states), SIZE, SIZE, 3)
        for row in np.linspace(0, len(states) - 1, 9).astype(int):  # episode boundaries of chunks included
            env.set_render_state(states[row])
            np.testing.assert_array_equal(frames[row], env.scene.render(cam, SIZE, SIZE))


def test_frame_cache_chunks_cover_the_episodes_once_in_order():
    lengths = [50, 3, 400, 7, 7, 2000, 1, 90]
    for workers in (1, 2, 8):
        chunks = chunk_episodes(lengths, workers, cap=300)
        assert [a for a, _ in chunks] == [0] + [b for _, b in chunks[:-1]] and chunks[-1][1] == len(lengths)
        for a, b in chunks:  # a chunk over the cap is one long episode
            assert sum(lengths[a:b]) <= 300 or b - a == 1
    assert len(chunk_episodes([100] * 40, 2)) == 8  # about four chunks a worker


def test_item_frames_are_renders_of_item_states_and_do_not_share_the_render_buffer(built):
    ds, _ = built
    plain = AugmentedDemoDataset(
        ds.episodes,
        [],
        cameras=["agentview"],
        image_size=SIZE,
        obs_horizon=2,
        progress=False,
        cache_dir=ds.cache.dir.parent,
    )
    first, second = plain.canonical_item(10), plain.canonical_item(len(plain) - 1)
    kept = first["images"]["agentview"].clone()
    assert not torch.equal(kept, second["images"]["agentview"])
    assert torch.equal(first["images"]["agentview"], kept)  # the next item's render left it alone
    i = 37
    scene = plain._scene_env().scene
    states = plain.item_states(i)
    w = plain.index.window(i)
    assert np.array_equal(states, np.asarray(plain.episodes[w.episode].states)[w.obs_frames])
    for state, frame in zip(states, plain.canonical_item(i)["images"]["agentview"], strict=True):
        scene.set_pose_state(state)
        expected = torch.from_numpy(scene.render("agentview", SIZE, SIZE)).permute(2, 0, 1).float() / 255
        assert torch.equal(frame, expected)
    online = ds.item_states(i)  # drawn for (seed, epoch, index): the same draw the item renders
    assert np.array_equal(online, ds.item_states(i))


def test_a_batch_made_together_equals_its_items_made_one_by_one(built):
    ds, _ = built
    indices = [5, 3, 5, len(ds) - 1, 40]  # repeats and an episode edge included
    together = ds.__getitems__(indices)
    assert ds.__getitems__([]) == []
    for index, item in zip(indices, together, strict=True):
        alone = ds[index]
        assert item.keys() == alone.keys()
        for key in ("actions", "obs_is_pad", "action_is_pad"):
            assert torch.equal(item[key], alone[key])
        for group in ("images", "obs"):
            assert item[group].keys() == alone[group].keys()
            for name in item[group]:
                assert torch.equal(item[group][name], alone[group][name]), (index, group, name)
        assert (item["index"], item["episode"], item["t"]) == (alone["index"], alone["episode"], alone["t"])


def test_spawned_workers_build_their_own_scene_and_give_the_same_batch(built):
    ds, _ = built
    order = [0, 7, 40, len(ds) - 1]
    subset = torch.utils.data.Subset(ds, order)
    here = next(iter(DataLoader(subset, batch_size=4, num_workers=0)))
    loader = DataLoader(subset, batch_size=4, num_workers=1, multiprocessing_context="spawn")
    spawned = next(iter(loader))
    assert torch.equal(here["images"]["agentview"], spawned["images"]["agentview"])
    assert torch.equal(here["obs"]["object"], spawned["obs"]["object"])  # the online draws agree too
    assert torch.equal(here["actions"], spawned["actions"])


def test_a_read_only_source_folder_is_never_written_to(demos, tmp_path):
    source_dir = tmp_path / "read_only"
    source_dir.mkdir()
    path = source_dir / "demos.hdf5"
    write_robomimic(demos, path)
    before = {p.name: p.stat().st_mtime_ns for p in source_dir.iterdir()}
    source_dir.chmod(0o555)
    path.chmod(0o444)
    try:
        ds = AugmentedDemoDataset(
            path,
            [CausalResample(num_per_episode=1)],
            cameras=[],
            cache_dir=tmp_path / "cache",
            progress=False,
        )
        assert ds.cache.complete and len(ds) > 0 and ds.canonical_item(0)["actions"].shape[-1] == 7
    finally:
        source_dir.chmod(0o755)
    assert {p.name: p.stat().st_mtime_ns for p in source_dir.iterdir()} == before
