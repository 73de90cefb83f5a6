"""Every user error of the command line: one line on stderr, `rocoda: error:` first, exit status 2, and
nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from rocoda_torch.cli import main

FIXTURE = Path(__file__).parent / "fixtures" / "robosuite" / "stack_panda.hdf5"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["inspect", "{tmp}/missing.hdf5"], "expected an existing HDF5 file, got no such file"),
        (["inspect", "{tmp}/text.hdf5"], "expected an HDF5 file"),
        (["augment", "{tmp}/missing.hdf5", "--out", "{tmp}/o.hdf5"], "expected an existing HDF5 file"),
        (["augment", str(FIXTURE), "--out", "{tmp}/no/such/o.hdf5", "--se3", "1"], "its folder"),
        (["augment", str(FIXTURE), "--out", "{tmp}", "--se3", "1"], "exists; choose another --out"),
        (["augment", str(FIXTURE), "--out", "{tmp}/o.hdf5", "--se3", "-1"], "must be at least 0"),
        (["augment", str(FIXTURE), "--out", "{tmp}/o.hdf5", "--size", "0"], "must be at least 1"),
        (["augment", str(FIXTURE), "--out", "{tmp}/o.hdf5", "--se3", "x"], "invalid _non_negative_int value"),
        (
            ["augment", str(FIXTURE), "--out", "{tmp}/o.hdf5", "--render", "nocam", "--se3", "2"],
            "not in the scene",
        ),
        (["demo", "--task", "nope", "--out", "{tmp}/d"], "unknown task 'nope'"),
        (["demo", "--out", "{tmp}/text.hdf5"], "is a file"),
        (["demo", "--workers", "-3", "--out", "{tmp}/d"], "must be at least 0"),
        (["demo", "--num-demos", "0", "--out", "{tmp}/d"], "must be at least 1"),
        (["train", "{tmp}/missing.json", "--out", "{tmp}/run"], "no such config file"),
        (["train", "{tmp}/text.hdf5", "--out", "{tmp}/run"], "not a valid JSON file"),
        (["eval", "{tmp}/missing.pt"], "no such checkpoint"),
        (["eval", "{tmp}/text.hdf5"], "not a rocoda policy checkpoint"),
        (["eval", "{tmp}/text.hdf5", "--rollouts", "0"], "must be at least 1"),
        (["eval", "{tmp}/text.hdf5", "--variant", "sideways"], "invalid choice: 'sideways'"),
        (["nonsense"], "invalid choice: 'nonsense'"),
    ],
)
def test_each_user_error_is_one_line_with_status_2(argv, message, tmp_path, capsys):
    (tmp_path / "text.hdf5").write_text("not an HDF5 file\n")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    status = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert message in err[-1]
    assert err[-1].startswith("rocoda") and "error:" in err[-1]
    assert not any("Traceback" in line for line in err)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written
