"""`rocoda demo` end to end on a small scale: every output exists, is complete and says what it is."""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
from PIL import Image

from rocoda_torch.io.robomimic import read_robomimic


def test_rocoda_demo_runs_the_pipeline(tmp_path):
    out = tmp_path / "demo"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "rocoda_torch",
            "demo",
            "--out",
            str(out),
            "--num-demos",
            "3",
            "--num-generated",
            "3",
            "--workers",
            "0",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    text = result.stdout
    for label in (
        "expert source demos",
        "SE3Retarget",
        "CausalResample (episode mode)",
        "dataset",
        "preview",
    ):
        assert label in text
    source = read_robomimic(out / "stack_three_source.hdf5")
    assert len(source) == 3 and source[0].datagen is not None
    assert source[0].obs["agentview_image"].shape[1:] == (84, 84, 3)
    augmented_path = next(
        line.split()[-1] for line in text.splitlines() if line.startswith("augmented episodes")
    )
    augmented = read_robomimic(augmented_path)
    kinds = [e.provenance.augmentation for e in augmented]
    assert kinds.count("SE3Retarget") == 3 and kinds.count("CausalResample") == 3
    with h5py.File(augmented_path, "r") as f:  # the cache holds states, not frames
        assert not any(k.endswith("_image") for k in f["data/demo_0/obs"])
    preview = np.asarray(Image.open(out / "stack_three_preview.png"))
    assert preview.shape == (4 * 128, 6 * 128, 3) and preview.std() > 10
    assert not list(out.glob(".*partial*"))


def test_demo_user_errors_are_one_line(tmp_path, capsys):
    from rocoda_torch.cli import main

    assert main(["demo", "--task", "nope", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rocoda: error: unknown task 'nope'; built-in tasks are") and "\n" not in err
    existing = tmp_path / "a_file"
    existing.write_text("mine")
    assert main(["demo", "--out", str(existing)]) == 2
    assert "is a file" in capsys.readouterr().err and existing.read_text() == "mine"
    assert main(["demo", "--num-demos", "0"]) == 2  # argparse: must be at least 1
    assert "must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_closed_pipe_ends_quietly(tmp_path):
    import subprocess
    import sys

    from conftest import write_robomimic_file

    path = write_robomimic_file(tmp_path / "f.hdf5")
    inspect = subprocess.Popen(
        [sys.executable, "-m", "rocoda_torch", "inspect", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    inspect.stdout.close()  # the reader is gone before anything is written, as with `| head -c 0`
    _, err = inspect.communicate(timeout=120)
    assert inspect.returncode == 0 and b"Traceback" not in err and b"BrokenPipe" not in err
