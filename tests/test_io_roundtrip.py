"""Reading and writing robomimic files: lossless round trips, lazy images, and a writer that cannot
destroy its sources or leave half a file behind."""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import pickle
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from conftest import DEMO_LENGTHS, ENV_ARGS, random_poses, write_robomimic_file

from rocoda_torch.episodes import DatagenInfo, Episode, EpisodeMeta, EpisodeSet, LazyArray, Provenance
from rocoda_torch.io import read_robomimic, robomimic, write_robomimic
from rocoda_torch.io.robomimic import flatten_episode

ADDED_BY_WRITER = {"data": {"rocoda_meta"}, **{f"data/{d}": {"rocoda_provenance"} for d in DEMO_LENGTHS}}


def h5_tree(path: Path) -> dict[str, dict[str, Any]]:
    """Every group and dataset of a file: kind, shape, dtype, values and attributes."""
    tree: dict[str, dict[str, Any]] = {}

    def visit(name: str, obj: Any) -> None:
        node: dict[str, Any] = {"attrs": dict(obj.attrs.items())}
        if isinstance(obj, h5py.Dataset):
            node.update(kind="dataset", shape=obj.shape, dtype=obj.dtype, value=obj[()])
        else:
            node["kind"] = "group"
        tree[name] = node

    with h5py.File(path, "r") as f:
        tree["/"] = {"kind": "group", "attrs": dict(f.attrs.items())}
        f.visititems(visit)
    return tree


def assert_same_value(a: Any, b: Any, where: str) -> None:
    assert type(a) is type(b), f"{where}: {type(a).__name__} != {type(b).__name__}"
    if isinstance(a, np.ndarray | np.generic):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b), where
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), where
    else:
        assert a == b, where


def assert_same_tree(
    a: dict[str, Any], b: dict[str, Any], ignore_attrs: dict[str, set[str]] | None = None
) -> None:
    ignore_attrs = ignore_attrs or {}
    assert sorted(a) == sorted(b)
    for name, node in a.items():
        other = b[name]
        assert node["kind"] == other["kind"], name
        if node["kind"] == "dataset":
            assert node["shape"] == other["shape"] and node["dtype"] == other["dtype"], name
            assert_same_value(node["value"], other["value"], name)
        skip = ignore_attrs.get(name, set())
        attrs_a = {k: v for k, v in node["attrs"].items() if k not in skip}
        attrs_b = {k: v for k, v in other["attrs"].items() if k not in skip}
        assert sorted(attrs_a) == sorted(attrs_b), name
        for key, value in attrs_a.items():
            assert_same_value(value, attrs_b[key], f"{name}.attrs[{key}]")


def assert_same_episode_sets(a: EpisodeSet, b: EpisodeSet) -> None:
    assert a.names == b.names
    assert a.meta == b.meta
    assert a.filter_keys == b.filter_keys
    for attrs_a, attrs_b in ((a.attrs, b.attrs), (a.file_attrs, b.file_attrs)):
        assert sorted(attrs_a) == sorted(attrs_b)
        for key in attrs_a:
            assert_same_value(attrs_a[key], attrs_b[key], key)
    for ea, eb in zip(a, b, strict=True):
        assert ea.provenance == eb.provenance
        assert (ea.datagen is None) == (eb.datagen is None)
        flat_a, flat_b = flatten_episode(ea), flatten_episode(eb)
        assert sorted(flat_a) == sorted(flat_b)
        for rel in flat_a:
            assert type(flat_a[rel]) is type(flat_b[rel]), rel
            assert_same_value(np.asarray(flat_a[rel]), np.asarray(flat_b[rel]), f"{ea.name}/{rel}")
        assert sorted(ea.attrs) == sorted(eb.attrs)
        for key in ea.attrs:
            assert_same_value(ea.attrs[key], eb.attrs[key], f"{ea.name}.attrs[{key}]")


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def partial_files(directory: Path) -> list[str]:
    return [p.name for p in directory.iterdir() if ".partial-" in p.name]


def test_round_trip_keeps_every_array_and_attribute(robomimic_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.hdf5"
    write_robomimic(read_robomimic(robomimic_file), out)
    # The writer only adds rocoda's own metadata; everything the source held comes back bit for bit.
    assert_same_tree(h5_tree(robomimic_file), h5_tree(out), ignore_attrs=ADDED_BY_WRITER)


def test_second_round_trip_is_exact(robomimic_file: Path, tmp_path: Path) -> None:
    first, second = tmp_path / "first.hdf5", tmp_path / "second.hdf5"
    write_robomimic(read_robomimic(robomimic_file), first)
    once = read_robomimic(first)
    write_robomimic(once, second)
    assert_same_tree(h5_tree(first), h5_tree(second))
    assert_same_episode_sets(once, read_robomimic(second))


def test_read_fills_the_episode_model(robomimic_file: Path) -> None:
    episodes = read_robomimic(robomimic_file)
    assert episodes.path == str(robomimic_file)
    assert episodes.filter_keys == {"train": ["demo_0", "demo_10"], "valid": ["demo_2"]}
    assert episodes.meta.env_args == ENV_ARGS and episodes.meta.env_name == "Lift"
    assert episodes.meta.cameras == ("agentview",)
    assert [e.name for e in episodes.meta.entities] == ["cube"]
    assert episodes.attrs == {"mimicgen_version": np.int32(1)}
    assert episodes.file_attrs == {"created_by": "rocoda tests"}
    demo = episodes["demo_10"]
    assert len(demo) == 9 and demo.states.shape == (9, 10)
    assert demo.attrs["model_file"].startswith("<mujoco")
    assert demo.eef_pose().shape == (9, 4, 4) and demo.object_pose("cube").shape == (9, 4, 4)
    assert set(demo.datagen.subtask_term_signals) == {"grasp"}
    assert set(demo.extras) == {"action_dict/abs_pos"}
    assert demo.provenance == Provenance(str(robomimic_file.resolve()), "demo_10", "source")
    with h5py.File(robomimic_file, "r") as f:
        np.testing.assert_array_equal(demo.actions, f["data/demo_10/actions"][()])


def test_demos_are_ordered_numerically(robomimic_file: Path) -> None:
    assert read_robomimic(robomimic_file).names == ["demo_0", "demo_2", "demo_10"]


def test_image_obs_are_lazy_and_index_like_the_file(robomimic_file: Path) -> None:
    demo = read_robomimic(robomimic_file)["demo_0"]
    frames = demo.obs["agentview_image"]
    assert isinstance(frames, LazyArray) and isinstance(demo.next_obs["agentview_image"], LazyArray)
    assert isinstance(demo.obs["robot0_eef_pos"], np.ndarray)
    assert frames.shape == (12, 8, 8, 3) and frames.dtype == np.uint8 and len(frames) == 12
    with h5py.File(robomimic_file, "r") as f:
        stored = f["data/demo_0/obs/agentview_image"][()]
    np.testing.assert_array_equal(frames[3], stored[3])
    np.testing.assert_array_equal(frames[2:9:3], stored[2:9:3])
    np.testing.assert_array_equal(np.asarray(frames), stored)


def test_opening_does_not_read_images(tmp_path: Path) -> None:
    # Frames stored in an external file that does not exist: any read of them would fail.
    path = write_robomimic_file(tmp_path / "external.hdf5")
    with h5py.File(path, "r+") as f:
        del f["data/demo_2/obs/agentview_image"]
        missing = str(tmp_path / "frames-not-there.bin")
        f["data/demo_2/obs"].create_dataset(
            "agentview_image", shape=(7, 8, 8, 3), dtype=np.uint8, external=[(missing, 0, h5py.h5f.UNLIMITED)]
        )
    frames = read_robomimic(path)["demo_2"].obs["agentview_image"]
    assert frames.shape == (7, 8, 8, 3)
    with pytest.raises(OSError):
        frames[0]


def _lazy_sum(lazy: LazyArray) -> int:
    return int(lazy[1:4].astype(np.int64).sum())


@pytest.mark.parametrize("method", ["spawn", "fork"])
def test_lazy_array_reads_in_a_child_process(robomimic_file: Path, method: str) -> None:
    lazy = read_robomimic(robomimic_file)["demo_2"].obs["agentview_image"]
    expected = _lazy_sum(lazy)  # the parent opens its own cached handle first, as a DataLoader would
    clone = pickle.loads(pickle.dumps(lazy))
    assert (clone.path, clone.key, clone.shape, clone.dtype) == (lazy.path, lazy.key, lazy.shape, lazy.dtype)
    with multiprocessing.get_context(method).Pool(1) as pool:
        assert pool.apply(_lazy_sum, (lazy,)) == expected


def test_writer_refuses_to_overwrite_its_source(robomimic_file: Path, tmp_path: Path) -> None:
    before = file_hash(robomimic_file)
    episodes = read_robomimic(robomimic_file)
    link = tmp_path / "link.hdf5"
    link.symlink_to(robomimic_file)
    hard = tmp_path / "hard.hdf5"
    os.link(robomimic_file, hard)
    for target in (robomimic_file, link, hard, str(robomimic_file)):
        with pytest.raises(ValueError, match="refusing to write") as info:
            write_robomimic(episodes, target)
        assert str(Path(target).absolute()) in str(info.value)
    assert file_hash(robomimic_file) == before
    assert partial_files(tmp_path) == []


def test_writer_refuses_a_file_lazy_arrays_still_read(robomimic_file: Path, tmp_path: Path) -> None:
    # An in-memory set whose images still live in the source file, with no path or provenance pointing at it.
    demo = read_robomimic(robomimic_file)["demo_0"]
    demo.provenance = Provenance()
    with pytest.raises(ValueError, match="refusing"):
        write_robomimic(EpisodeSet([demo]), robomimic_file)


def test_failed_write_leaves_no_file(
    robomimic_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    episodes = read_robomimic(robomimic_file)
    calls = {"n": 0}
    real_write_array = robomimic.write_array

    def failing_write_array(*args: Any, **kwargs: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 30:  # well into the second demo
            raise RuntimeError("disk on fire")
        real_write_array(*args, **kwargs)

    monkeypatch.setattr(robomimic, "write_array", failing_write_array)
    target = tmp_path / "out.hdf5"
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_robomimic(episodes, target)
    assert not target.exists()
    assert partial_files(tmp_path) == []


def test_failed_write_keeps_the_previous_file(robomimic_file: Path, tmp_path: Path, monkeypatch) -> None:
    episodes = read_robomimic(robomimic_file)
    target = tmp_path / "out.hdf5"
    write_robomimic(episodes, target)
    before = file_hash(target)

    def failing_write_demo(*args: Any, **kwargs: Any) -> None:
        raise KeyboardInterrupt  # a user's Ctrl-C mid-write

    monkeypatch.setattr(robomimic, "_write_demo", failing_write_demo)
    with pytest.raises(KeyboardInterrupt):
        write_robomimic(episodes, target)
    assert file_hash(target) == before
    assert partial_files(tmp_path) == []


def test_lazy_arrays_are_copied_in_blocks(robomimic_file: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(robomimic, "COPY_ROWS", 5)  # 12 rows: blocks of 5, 5 and 2
    out = tmp_path / "out.hdf5"
    write_robomimic(read_robomimic(robomimic_file), out)
    with h5py.File(robomimic_file, "r") as a, h5py.File(out, "r") as b:
        key = "data/demo_0/obs/agentview_image"
        np.testing.assert_array_equal(a[key][()], b[key][()])
        assert b[key].chunks == (1, 8, 8, 3) and b[key].compression == "gzip"


def test_uncompressed_images_are_still_chunked_per_frame(robomimic_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.hdf5"
    write_robomimic(read_robomimic(robomimic_file), out, compress_images=False)
    with h5py.File(out, "r") as f:
        ds = f["data/demo_10/next_obs/agentview_image"]
        assert ds.chunks == (1, 8, 8, 3) and ds.compression is None


def test_large_low_dim_obs_stay_on_disk(robomimic_file: Path, monkeypatch) -> None:
    monkeypatch.setattr(robomimic, "LAZY_BYTES", 100)
    demo = read_robomimic(robomimic_file)["demo_0"]
    assert isinstance(demo.obs["object"], LazyArray)  # 12 x 10 float64 = 960 bytes
    assert isinstance(demo.obs["robot0_gripper_qpos"], np.ndarray)  # 12 x 2 float32 = 96 bytes
    assert isinstance(demo.states, np.ndarray)  # states are always in memory


def test_subset_by_filter_key(robomimic_file: Path, tmp_path: Path) -> None:
    episodes = read_robomimic(robomimic_file)
    train = episodes.subset("train")
    assert train.names == ["demo_0", "demo_10"] and train.total_samples == 21
    out = tmp_path / "train.hdf5"
    write_robomimic(train, out)
    back = read_robomimic(out)
    assert back.names == ["demo_0", "demo_10"]
    assert back.filter_keys["train"] == ["demo_0", "demo_10"]
    assert set(back.filter_keys["valid"]) <= {"demo_0", "demo_10"}  # restricted to the demos kept
    assert back.file_attrs.keys() == episodes.file_attrs.keys()
    with h5py.File(out, "r") as f:
        assert int(f["data"].attrs["total"]) == 21
    np.testing.assert_array_equal(back["demo_10"].actions, episodes["demo_10"].actions)


def _two_arm_episode(rng: np.random.Generator, name: str, steps: int) -> Episode:
    poses = random_poses(rng, steps * 2).reshape(steps, 2, 4, 4)
    return Episode(
        name=name,
        states=rng.normal(size=(steps, 5)),
        actions=rng.uniform(-1, 1, size=(steps, 14)).astype(np.float32),
        obs={"robot0_eef_pos": rng.normal(size=(steps, 3)), "robot1_eef_pos": rng.normal(size=(steps, 3))},
        datagen=DatagenInfo(eef_pose=poses, target_pose=poses.copy(), gripper_action=np.zeros((steps, 2))),
        phases={"robot0": np.arange(steps) // 3, "robot1": np.zeros(steps, dtype=np.int8)},
        provenance=Provenance("", "", "mirror", params={"axis": "y"}, seed=7),
    )


def test_in_memory_set_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    meta = EpisodeMeta(task="lift_two", env_name="TwoArmLift", env_args={"env_name": "TwoArmLift"})
    episodes = EpisodeSet([_two_arm_episode(rng, f"demo_{i}", 4 + i) for i in (0, 1, 11)], meta)
    out = tmp_path / "generated.hdf5"
    write_robomimic(episodes, out)
    back = read_robomimic(out)
    assert back.names == ["demo_0", "demo_1", "demo_11"]
    assert back.meta == meta
    demo = back["demo_11"]
    assert demo.datagen.eef_pose.shape == (15, 2, 4, 4) and demo.eef_pose(1).shape == (15, 4, 4)
    assert demo.phases["robot1"].dtype == np.int8 and demo.actions.dtype == np.float32
    assert demo.rewards is None and demo.provenance.params == {"axis": "y"} and demo.provenance.seed == 7
    np.testing.assert_array_equal(demo.phases["robot0"], np.arange(15) // 3)


def test_writer_rejects_arrays_of_the_wrong_length(tmp_path: Path) -> None:
    episode = _two_arm_episode(np.random.default_rng(4), "demo_0", 6)
    episode.obs["robot0_eef_pos"] = episode.obs["robot0_eef_pos"][:5]
    target = tmp_path / "bad.hdf5"
    with pytest.raises(ValueError, match="obs/robot0_eef_pos has 5 rows, expected 6"):
        write_robomimic(EpisodeSet([episode]), target)
    assert not target.exists() and partial_files(tmp_path) == []


def test_rewriting_a_read_file_serves_the_new_contents(robomimic_file: Path, tmp_path: Path) -> None:
    # A cached read handle on the target must not keep serving the file that was replaced.
    target = tmp_path / "out.hdf5"
    write_robomimic(read_robomimic(robomimic_file), target)
    np.asarray(read_robomimic(target)["demo_0"].obs["agentview_image"])  # opens a cached handle
    other = read_robomimic(write_robomimic_file(tmp_path / "other.hdf5", seed=1))
    write_robomimic(other, target)
    frames = read_robomimic(target)["demo_2"].obs["agentview_image"]
    np.testing.assert_array_equal(np.asarray(frames), np.asarray(other["demo_2"].obs["agentview_image"]))


def test_writer_refuses_an_empty_set(tmp_path: Path) -> None:
    target = tmp_path / "empty.hdf5"
    with pytest.raises(ValueError, match="no episodes"):
        write_robomimic(EpisodeSet([]), target)
    assert not target.exists()


@pytest.mark.parametrize("layout", ["one_row_chunks", "gzip", "contiguous"])
def test_read_rows_matches_numpy_indexing_on_every_layout(tmp_path, layout):
    """The frame cache's row reader: any order, repeats, and the same answer as numpy on every storage
    layout (one uncompressed row per chunk takes the direct path, the others h5py's)."""
    from rocoda_torch.io.h5cache import read_rows

    data = np.random.default_rng(3).integers(0, 256, (40, 6, 5, 3), dtype=np.uint8)
    options = {
        "one_row_chunks": {"chunks": (1, 6, 5, 3)},
        "gzip": {"chunks": (4, 6, 5, 3), "compression": "gzip"},
        "contiguous": {},
    }[layout]
    with h5py.File(tmp_path / "f.hdf5", "w") as f:
        f.create_dataset("frames", data=data, **options)
    rows = np.array([7, 3, 39, 3, 0, 7, 21])
    with h5py.File(tmp_path / "f.hdf5", "r") as f:
        assert np.array_equal(read_rows(f["frames"], rows), data[rows])
        if layout == "one_row_chunks":
            with pytest.raises(IndexError, match="row 40 is outside /frames of 40 rows"):
                read_rows(f["frames"], [1, 40])
