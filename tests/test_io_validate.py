"""Malformed files: each is reported as one line naming the file, the key and what was expected."""

from __future__ import annotations

import pickle
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from rocoda_torch.cli import main
from rocoda_torch.io import DatasetError, read_robomimic, validate_robomimic

Mutation = Callable[[h5py.File], None]


def replace(f: h5py.File, key: str, value: np.ndarray) -> None:
    del f[key]
    f.create_dataset(key, data=value)


def edit(key: str, change: Callable[[np.ndarray], np.ndarray]) -> Mutation:
    """A mutation that rewrites dataset `key` with `change(old values)`."""
    return lambda f: replace(f, key, change(f[key][()]))


def set_item(index: tuple, value: float) -> Callable[[np.ndarray], np.ndarray]:
    def change(values: np.ndarray) -> np.ndarray:
        values[index] = value
        return values

    return change


def scale_quaternion_row(values: np.ndarray) -> np.ndarray:
    values[4] *= 1.5
    return values


def stretch_rotation(values: np.ndarray) -> np.ndarray:
    values[1, :3, :3] *= 1.1
    return values


def mirror_x_axis(values: np.ndarray) -> np.ndarray:
    values[:, :3, 0] *= -1  # still orthonormal, but a reflection
    return values


def set_mask(names: list[str]) -> Mutation:
    return lambda f: replace(f, "mask/valid", np.array(names, dtype="S"))


def set_attr(key: str, name: str, value: object) -> Mutation:
    def mutate(f: h5py.File) -> None:
        f[key].attrs[name] = value

    return mutate


def delete(key: str) -> Mutation:
    def mutate(f: h5py.File) -> None:
        del f[key]

    return mutate


def regroup(key: str) -> Mutation:
    def mutate(f: h5py.File) -> None:
        del f[key]
        f.create_group(key)

    return mutate


# (case id, mutation, HDF5 location in the message, words the message must contain)
CASES = [
    (
        "missing_actions",
        delete("data/demo_2/actions"),
        "data/demo_2/actions",
        "expected a dataset named 'actions'",
    ),
    (
        "states_a_group",
        regroup("data/demo_0/states"),
        "data/demo_0/states",
        "expected a dataset named 'states'",
    ),
    (
        "short_actions",
        edit("data/demo_0/actions", lambda v: v[:11]),
        "data/demo_0/actions",
        "expected 12 rows to match states, got 11",
    ),
    (
        "short_obs",
        edit("data/demo_10/obs/robot0_eef_pos", lambda v: v[:8]),
        "data/demo_10/obs/robot0_eef_pos",
        "expected 9 rows to match states, got 8",
    ),
    (
        "long_next_obs",
        edit("data/demo_2/next_obs/object", lambda v: np.concatenate([v, v[:1]])),
        "data/demo_2/next_obs/object",
        "expected 7 rows to match states, got 8",
    ),
    (
        "short_image",
        edit("data/demo_2/obs/agentview_image", lambda v: v[:6]),
        "data/demo_2/obs/agentview_image",
        "expected 7 rows to match states, got 6",
    ),
    (
        "short_rewards",
        edit("data/demo_2/rewards", lambda v: v[:3]),
        "data/demo_2/rewards",
        "expected 7 rows to match states, got 3",
    ),
    (
        "short_gripper_action",
        edit("data/demo_0/datagen_info/gripper_action", lambda v: v[:2]),
        "data/demo_0/datagen_info/gripper_action",
        "expected 12 rows to match states, got 2",
    ),
    (
        "short_subtask_signal",
        edit("data/demo_0/datagen_info/subtask_term_signals/grasp", lambda v: v[:2]),
        "data/demo_0/datagen_info/subtask_term_signals/grasp",
        "expected 12 rows to match states, got 2",
    ),
    (
        "nan_actions",
        edit("data/demo_0/actions", set_item((3, 2), np.nan)),
        "data/demo_0/actions",
        "expected finite values, got nan at index (3, 2)",
    ),
    (
        "nan_states",
        edit("data/demo_10/states", set_item((0, 0), np.nan)),
        "data/demo_10/states",
        "expected finite values, got nan",
    ),
    (
        "nan_low_dim_obs",
        edit("data/demo_2/obs/robot0_eef_pos", set_item((5, 1), np.nan)),
        "data/demo_2/obs/robot0_eef_pos",
        "expected finite values, got nan at index (5, 1)",
    ),
    (
        "inf_object_pose",
        edit("data/demo_2/datagen_info/object_poses/cube", set_item((2, 0, 3), np.inf)),
        "data/demo_2/datagen_info/object_poses/cube",
        "expected finite values, got inf at index (2, 0, 3)",
    ),
    (
        "inf_eef_pose",
        edit("data/demo_10/datagen_info/eef_pose", set_item((0, 1, 1), -np.inf)),
        "data/demo_10/datagen_info/eef_pose",
        "expected finite values, got -inf",
    ),
    (
        "non_unit_quaternion",
        edit("data/demo_10/obs/robot0_eef_quat", scale_quaternion_row),
        "data/demo_10/obs/robot0_eef_quat",
        "expected unit quaternions (norm within 0.001 of 1), got norm 1.5 at row 4",
    ),
    (
        "quaternion_width",
        edit("data/demo_10/next_obs/robot0_eef_quat", lambda v: v[:, :3]),
        "data/demo_10/next_obs/robot0_eef_quat",
        "expected quaternions of shape (T, 4)",
    ),
    (
        "non_orthonormal_pose",
        edit("data/demo_0/datagen_info/eef_pose", stretch_rotation),
        "data/demo_0/datagen_info/eef_pose",
        "expected an orthonormal rotation block",
    ),
    (
        "reflected_pose",
        edit("data/demo_0/datagen_info/target_pose", mirror_x_axis),
        "data/demo_0/datagen_info/target_pose",
        "det -1",
    ),
    (
        "bad_last_row",
        edit("data/demo_0/datagen_info/target_pose", set_item((5, 3, 0), 0.5)),
        "data/demo_0/datagen_info/target_pose",
        "expected last row [0, 0, 0, 1], got [0.5, 0.0, 0.0, 1.0] at pose 5",
    ),
    (
        "float_image",
        edit("data/demo_2/obs/agentview_image", lambda v: v.astype(np.float32)),
        "data/demo_2/obs/agentview_image",
        "expected dtype uint8 for an image (T, H, W, C), got float32",
    ),
    (
        "int_actions",
        edit("data/demo_0/actions", lambda v: v.astype(np.int32)),
        "data/demo_0/actions",
        "expected a floating-point dtype, got int32",
    ),
    (
        "flat_actions",
        edit("data/demo_0/actions", lambda v: v.reshape(-1)),
        "data/demo_0/actions",
        "expected rank 2 (T, D), got rank 1 with shape (84,)",
    ),
    (
        "flat_pose",
        edit("data/demo_2/datagen_info/eef_pose", lambda v: v.reshape(7, 16)),
        "data/demo_2/datagen_info/eef_pose",
        "expected poses of shape (T, 4, 4) or (T, n_arms, 4, 4), got shape (7, 16)",
    ),
    (
        "image_rank",
        edit("data/demo_2/obs/agentview_image", lambda v: v.reshape(7, 8, 24)),
        "data/demo_2/obs/agentview_image",
        "expected rank 4 (T, H, W, C) for an image, got rank 3",
    ),
    (
        "rewards_rank",
        edit("data/demo_2/rewards", lambda v: v[:, None]),
        "data/demo_2/rewards",
        "expected rank 1 (T,), got rank 2",
    ),
    (
        "float_phases",
        lambda f: f.create_dataset("data/demo_0/phases/robot0", data=np.zeros(12)),
        "data/demo_0/phases/robot0",
        "expected an integer dtype, got float64",
    ),
    (
        "bad_mask_entry",
        set_mask(["demo_2", "demo_99"]),
        "mask/valid",
        "expected names of demos in data/, got demo_99",
    ),
    (
        "bad_total",
        set_attr("data", "total", 27),
        "data.attrs[total]",
        "expected 28 (the sum of num_samples), got 27",
    ),
    (
        "bad_num_samples",
        set_attr("data/demo_2", "num_samples", 8),
        "data/demo_2/attrs[num_samples]",
        "expected 7 to match states rows, got 8",
    ),
    (
        "bad_env_args",
        set_attr("data", "env_args", "{not json"),
        "data.attrs[env_args]",
        "expected a JSON string",
    ),
    (
        "bad_provenance",
        set_attr("data/demo_0", "rocoda_provenance", '{"colour": 1}'),
        "data/demo_0/attrs[rocoda_provenance]",
        "expected a JSON string of the right fields",
    ),
    ("no_data_group", delete("data"), "data", "expected a 'data' group"),
    (
        "no_demos",
        lambda f: [f["data"].pop(n) for n in list(f["data"])],
        "data",
        "expected at least one demo group",
    ),
]
SUBPROCESS_CASES = {"missing_actions", "short_obs", "nan_actions", "non_unit_quaternion"}


def malformed_file(tmp_path: Path, source: Path, mutate: Mutation) -> Path:
    path = tmp_path / "bad.hdf5"
    path.write_bytes(source.read_bytes())
    with h5py.File(path, "r+") as f:
        mutate(f)
    return path


def run_inspect_subprocess(path: Path) -> tuple[int, str, str]:
    done = subprocess.run(
        [sys.executable, "-m", "rocoda_torch", "inspect", str(path)],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    return done.returncode, done.stdout, done.stderr


def run_inspect_main(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["inspect", str(path)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_user_error(code: int, out: str, err: str, path: Path, location: str, words: str) -> None:
    assert code == 2
    assert out == ""
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"rocoda: error: {path}: ")
    assert f": {location}: " in lines[0]
    assert words in lines[0]


@pytest.mark.parametrize(("case", "mutate", "location", "words"), CASES, ids=[c[0] for c in CASES])
def test_malformed_file_is_one_line_error(
    tmp_path, robomimic_file, capsys, case, mutate, location, words
) -> None:
    path = malformed_file(tmp_path, robomimic_file, mutate)
    if case in SUBPROCESS_CASES:
        code, out, err = run_inspect_subprocess(path)
    else:
        code, out, err = run_inspect_main(path, capsys)
    assert_user_error(code, out, err, path, location, words)


def test_truncated_file(tmp_path: Path, robomimic_file: Path) -> None:
    path = tmp_path / "truncated.hdf5"
    data = robomimic_file.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    code, out, err = run_inspect_subprocess(path)
    assert code == 2 and out == "" and "Traceback" not in err and len(err.splitlines()) == 1
    assert err.startswith(f"rocoda: error: {path}: expected an HDF5 file, got ")
    assert "truncated" in err


def test_text_file_is_not_hdf5(tmp_path: Path) -> None:
    path = tmp_path / "notes.hdf5"
    path.write_text("these are not the demos you are looking for\n")
    code, out, err = run_inspect_subprocess(path)
    assert code == 2 and out == "" and "Traceback" not in err and len(err.splitlines()) == 1
    assert err.startswith(f"rocoda: error: {path}: expected an HDF5 file, got ")


def test_missing_file(tmp_path: Path, capsys) -> None:
    path = tmp_path / "nowhere.hdf5"
    code, out, err = run_inspect_main(path, capsys)
    assert code == 2 and out == ""
    assert err == f"rocoda: error: {path}: expected an existing HDF5 file, got no such file\n"


def test_directory_is_not_a_file(tmp_path: Path, capsys) -> None:
    code, _, err = run_inspect_main(tmp_path, capsys)
    assert code == 2 and err == f"rocoda: error: {tmp_path}: expected an HDF5 file, got a directory\n"


def test_error_fields_and_message(tmp_path: Path, robomimic_file: Path) -> None:
    path = malformed_file(tmp_path, robomimic_file, edit("data/demo_10/actions", lambda v: v[:8]))
    with pytest.raises(DatasetError) as info:
        read_robomimic(path)
    error = info.value
    assert (error.file, error.demo, error.key) == (str(path), "demo_10", "actions")
    assert (error.expected, error.got) == ("9 rows to match states", "8")
    assert str(error) == f"{path}: data/demo_10/actions: expected 9 rows to match states, got 8"
    assert isinstance(error, ValueError)
    clone = pickle.loads(pickle.dumps(error))
    assert str(clone) == str(error) and clone.demo == "demo_10"


def test_valid_file_passes_and_validation_can_be_skipped(tmp_path: Path, robomimic_file: Path) -> None:
    validate_robomimic(robomimic_file)
    path = malformed_file(tmp_path, robomimic_file, edit("data/demo_0/actions", set_item((0, 0), np.nan)))
    with pytest.raises(DatasetError, match="finite"):
        validate_robomimic(path)
    # validate=False trusts the file: the NaN is read as is.
    assert np.isnan(read_robomimic(path, validate=False)["demo_0"].actions[0, 0])


def test_validation_never_reads_images(tmp_path: Path, robomimic_file: Path) -> None:
    # Frames in a missing external file: reading them raises, so passing proves they were not read.
    def external_frames(f: h5py.File) -> None:
        del f["data/demo_0/obs/agentview_image"]
        f["data/demo_0/obs"].create_dataset(
            "agentview_image",
            shape=(12, 8, 8, 3),
            dtype=np.uint8,
            external=[(str(tmp_path / "absent.bin"), 0, h5py.h5f.UNLIMITED)],
        )

    validate_robomimic(malformed_file(tmp_path, robomimic_file, external_frames))


def test_two_arm_poses_are_valid(tmp_path: Path, robomimic_file: Path) -> None:
    def two_arms(f: h5py.File) -> None:
        for key in ("eef_pose", "target_pose"):
            poses = f[f"data/demo_2/datagen_info/{key}"][()]
            replace(f, f"data/demo_2/datagen_info/{key}", np.stack([poses, poses], axis=1))

    validate_robomimic(malformed_file(tmp_path, robomimic_file, two_arms))


def test_float_depth_maps_are_not_images(tmp_path: Path, robomimic_file: Path) -> None:
    def depth(f: h5py.File) -> None:
        f.create_dataset("data/demo_2/obs/agentview_depth", data=np.ones((7, 8, 8, 1), dtype=np.float32))

    validate_robomimic(malformed_file(tmp_path, robomimic_file, depth))
