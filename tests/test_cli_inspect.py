"""`rocoda inspect`, `--version` and the argument handling of `rocoda demo`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import DEMO_LENGTHS

import rocoda_torch
from rocoda_torch.cli import build_parser, main
from rocoda_torch.io import read_robomimic, summarize, write_robomimic


def inspect_json(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    assert main(["inspect", str(path), "--json"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    return json.loads(captured.out)


def test_inspect_json_counts(robomimic_file: Path, capsys) -> None:
    summary = inspect_json(robomimic_file, capsys)
    assert summary["file"] == str(robomimic_file.resolve())
    assert summary["n_demos"] == 3 and summary["total_samples"] == sum(DEMO_LENGTHS.values())
    assert summary["lengths"] == {"min": 7, "mean": 28 / 3, "max": 12}
    assert summary["filter_keys"] == {"train": 2, "valid": 1}
    assert summary["datagen_info"] == {"present": True, "demos": 3}
    assert summary["env_name"] == "Lift" and summary["meta_source"] == "inferred"
    assert summary["cameras"] == ["agentview"]
    assert summary["entities"] == [{"name": "cube", "kind": "object"}]
    assert summary["arms"] == ["robot0"]
    assert summary["action_space"]["kind"] == "delta_eef" and summary["action_space"]["dim"] == 7
    keys = summary["keys"]
    assert keys["obs/agentview_image"] == {"shape": [8, 8, 3], "dtype": "uint8"}
    assert keys["obs/robot0_gripper_qpos"] == {"shape": [2], "dtype": "float32"}
    assert keys["datagen_info/eef_pose"] == {"shape": [4, 4], "dtype": "float64"}
    assert keys["rewards"] == {"shape": [], "dtype": "float64"}
    assert keys["action_dict/abs_pos"]["shape"] == [3]
    assert summary["key_differences"] == {"count": 0, "demos": []}


def test_inspect_notes_demos_with_other_keys(robomimic_file: Path, capsys) -> None:
    with h5py.File(robomimic_file, "r+") as f:
        del f["data/demo_10/next_obs/object"]
        f.create_dataset("data/demo_10/obs/extra_sensor", data=np.zeros((9, 2)))
    summary = inspect_json(robomimic_file, capsys)
    assert summary["key_differences"] == {
        "count": 1,
        "demos": [{"demo": "demo_10", "missing": ["next_obs/object"], "extra": ["obs/extra_sensor"]}],
    }
    assert main(["inspect", str(robomimic_file)]) == 0
    assert "demo_10: missing ['next_obs/object'], extra ['obs/extra_sensor']" in capsys.readouterr().out


def test_inspect_reads_rocoda_meta(robomimic_file: Path, tmp_path: Path, capsys) -> None:
    episodes = read_robomimic(robomimic_file)
    episodes.meta.task = "lift_cube"
    episodes.meta.cameras = ("agentview", "wrist")
    out = tmp_path / "with_meta.hdf5"
    write_robomimic(episodes, out)
    summary = inspect_json(out, capsys)
    assert summary["meta_source"] == "rocoda_meta"
    assert summary["task"] == "lift_cube" and summary["cameras"] == ["agentview", "wrist"]


def test_inspect_text_summary(robomimic_file: Path, capsys) -> None:
    assert main(["inspect", str(robomimic_file)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split() == ["file", str(robomimic_file.resolve())]
    assert "3 (28 samples)" in out and "min 7  mean 9.3  max 12" in out
    assert "train (2), valid (1)" in out and "yes (3/3 demos)" in out
    image_row = next(line for line in lines if line.startswith("obs/agentview_image"))
    assert image_row.split() == ["obs/agentview_image", "(8,", "8,", "3)", "uint8"]
    assert next(line for line in lines if line.startswith("rewards ")).split() == ["rewards", "()", "float64"]


def test_summarize_matches_cli(robomimic_file: Path, capsys) -> None:
    cli = inspect_json(robomimic_file, capsys)
    scene = cli.pop("scene")
    assert summarize(robomimic_file) == cli
    # The file's model_file is a stand-in with no joints: the CLI says why there is no simulator.
    assert scene["simulator"] == "none" and "demo_0" in scene["reason"] and "states" in scene["reason"]


def test_python_dash_m_inspect(robomimic_file: Path, tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "rocoda_torch", "inspect", "--json", str(robomimic_file)],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["n_demos"] == 3


def test_version(capsys) -> None:
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"rocoda {rocoda_torch.__version__}"


def test_usage_errors_exit_2(capsys) -> None:
    assert main([]) == 2
    assert main(["frobnicate"]) == 2
    assert main(["demo", "--num-demos", "0"]) == 2
    assert "usage: rocoda" in capsys.readouterr().err


def test_demo_arguments() -> None:
    args = build_parser().parse_args(["demo"])
    assert (args.task, args.out, args.num_demos, args.seed, args.quiet) == (
        "stack_three",
        "./rocoda_demo_out",
        10,
        0,
        False,
    )
    args = build_parser().parse_args(
        ["demo", "--task", "lift", "--out", "/tmp/x", "--num-demos", "3", "--seed", "5", "--quiet"]
    )
    assert (args.task, args.out, args.num_demos, args.seed, args.quiet) == ("lift", "/tmp/x", 3, 5, True)
