"""Fixtures for the I/O and CLI tests: small, valid robomimic / MimicGen files written with h5py."""

from __future__ import annotations

import os

# Offscreen rendering for every test; must be set before the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

DEMO_LENGTHS = {"demo_0": 12, "demo_2": 7, "demo_10": 9}
STATE_DIM, ACTION_DIM = 10, 7
ENV_ARGS = {"env_name": "Lift", "type": 1, "env_kwargs": {"controller_configs": {"control_delta": True}}}
IMAGE_SHAPE = (8, 8, 3)


def unit_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rotation_matrices(quats_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = quats_xyzw.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rotation_matrices(unit_quaternions(rng, n))
    poses[:, :3, 3] = rng.uniform(-0.5, 0.5, size=(n, 3))
    return poses


def _obs(rng: np.random.Generator, steps: int) -> dict[str, np.ndarray]:
    return {
        "robot0_eef_pos": rng.normal(size=(steps, 3)),
        "robot0_eef_quat": unit_quaternions(rng, steps),
        "robot0_gripper_qpos": rng.normal(size=(steps, 2)).astype(np.float32),
        "object": rng.normal(size=(steps, 10)),
        "agentview_image": rng.integers(0, 256, size=(steps, *IMAGE_SHAPE), dtype=np.uint8),
    }


def write_demo(group: h5py.Group, rng: np.random.Generator, steps: int) -> None:
    group.create_dataset("states", data=rng.normal(size=(steps, STATE_DIM)))
    group.create_dataset("actions", data=rng.uniform(-1, 1, size=(steps, ACTION_DIM)))
    group.create_dataset("rewards", data=(np.arange(steps) == steps - 1).astype(np.float64))
    group.create_dataset("dones", data=(np.arange(steps) == steps - 1).astype(np.int64))
    for prefix in ("obs", "next_obs"):
        for key, value in _obs(rng, steps).items():
            group.create_dataset(f"{prefix}/{key}", data=value)
    dg = group.create_group("datagen_info")
    dg.create_dataset("eef_pose", data=random_poses(rng, steps))
    dg.create_dataset("target_pose", data=random_poses(rng, steps))
    dg.create_dataset("object_poses/cube", data=random_poses(rng, steps))
    dg.create_dataset("gripper_action", data=rng.uniform(-1, 1, size=(steps, 1)))
    dg.create_dataset("subtask_term_signals/grasp", data=(np.arange(steps) > steps // 2).astype(np.int64))
    group.create_dataset("action_dict/abs_pos", data=rng.normal(size=(steps, 3)).astype(np.float32))
    group.attrs["num_samples"] = steps
    group.attrs["model_file"] = "<mujoco model='lift'><worldbody/></mujoco>"


def write_robomimic_file(path: Path, seed: int = 0) -> Path:
    """A valid three-demo file (demo_0, demo_2, demo_10) with every kind of key rocoda reads."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        f.attrs["created_by"] = "rocoda tests"
        data = f.create_group("data")
        for name, steps in DEMO_LENGTHS.items():
            write_demo(data.create_group(name), rng, steps)
        data.attrs["total"] = sum(DEMO_LENGTHS.values())
        data.attrs["env_args"] = json.dumps(ENV_ARGS, indent=4)
        data.attrs["mimicgen_version"] = np.int32(1)
        f.create_dataset("mask/train", data=np.array(["demo_0", "demo_10"], dtype="S"))
        f.create_dataset("mask/valid", data=np.array(["demo_2"], dtype="S"))
    return path


@pytest.fixture
def robomimic_file(tmp_path: Path) -> Path:
    return write_robomimic_file(tmp_path / "source.hdf5")
