"""Loading a dataset's model_file: asset paths re-pointed to a local root, untrusted paths refused, and
one-line errors for files that cannot be simulated."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import mujoco
import numpy as np
import pytest
from PIL import Image

from rocoda_torch.cli import main
from rocoda_torch.io import read_robomimic
from rocoda_torch.sim.boundary import make_env
from rocoda_torch.sim.model_env import RecordedSceneError
from rocoda_torch.sim.model_file import ModelFileError, load_model, prepare_xml
from rocoda_torch.sim.robosuite_names import NamingError

FIXTURE = Path(__file__).parent / "fixtures" / "robosuite" / "stack_panda.hdf5"


@pytest.fixture
def root(tmp_path: Path) -> Path:
    """An asset root named like robosuite's package, with one texture."""
    r = tmp_path / "site" / "robosuite"
    (r / "models" / "assets" / "textures").mkdir(parents=True)
    Image.new("RGB", (8, 8), (200, 30, 30)).save(r / "models" / "assets" / "textures" / "red.png")
    return r


def model(texture_file: str, extra: str = "") -> str:
    return f"""<mujoco model="t"><asset><texture name="red" type="2d" file="{texture_file}"/>
      <material name="m" texture="red"/></asset>{extra}
      <worldbody><geom name="floor" type="plane" size="1 1 0.1" material="m"/></worldbody></mujoco>"""


def test_recorded_absolute_paths_are_repointed_to_the_local_root(root):
    recorded = "/home/someone/venv/lib/python3.10/site-packages/robosuite/models/assets/textures/red.png"
    m = load_model(model(recorded), [root])
    assert m.ntex == 1 and m.tex_width[0] == 8
    assert str(root / "models/assets/textures/red.png") in prepare_xml(model(recorded), [root])


@pytest.mark.parametrize(
    ("path", "words"),
    [
        ("/etc/hostname", "outside every asset root"),
        ("/x/robosuite/../../../etc/hostname", "escapes the asset root"),
        ("/x/robosuite/models/assets/textures/../../../../../etc/hostname", "escapes the asset root"),
    ],
)
def test_paths_outside_the_asset_roots_are_refused(root, path, words):
    with pytest.raises(ModelFileError, match=words):
        load_model(model(path), [root])


def test_includes_are_expanded_inside_the_roots_and_refused_outside(root, tmp_path):
    inner = root / "models" / "assets" / "extra.xml"
    inner.write_text('<mujoco><worldbody><geom name="ball" type="sphere" size="0.1"/></worldbody></mujoco>')
    tex = str(root / "models/assets/textures/red.png")
    m = load_model(model(tex, f'<include file="{inner}"/>'), [root])
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ball") >= 0
    outside = tmp_path / "evil.xml"
    outside.write_text("<mujoco/>")
    with pytest.raises(ModelFileError, match="outside every asset root"):
        load_model(model(tex, f'<include file="{outside}"/>'), [root])


def test_a_missing_asset_names_the_file_and_how_to_supply_a_root(root):
    recorded = "/old/site-packages/robosuite/models/assets/meshes/arm/link7.png"
    with pytest.raises(ModelFileError) as err:
        load_model(model(recorded), [root])
    message = str(err.value)
    assert "link7.png" in message and "ROCODA_ASSET_ROOTS" in message and "\n" not in message
    with pytest.raises(ModelFileError, match="no asset root is known"):
        prepare_xml(model(recorded), [])


def test_invalid_xml_and_non_mjcf_are_errors(root):
    with pytest.raises(ModelFileError, match="not valid XML"):
        load_model("<mujoco><worldbody>", [root])
    with pytest.raises(ModelFileError, match="expected an MJCF model"):
        load_model("<robot name='urdf'/>", [root])


def copy_fixture(tmp_path: Path, change) -> Path:
    path = tmp_path / "changed.hdf5"
    path.write_bytes(FIXTURE.read_bytes())
    with h5py.File(path, "a") as f:
        change(f)
    return path


def test_no_model_file_is_a_clear_error(tmp_path):
    path = copy_fixture(
        tmp_path, lambda f: [f[f"data/{d}"].attrs.__delitem__("model_file") for d in f["data"]]
    )
    with pytest.raises(RecordedSceneError, match=r"demo 'demo_0': no 'model_file' attribute"):
        make_env(read_robomimic(path))


def test_states_that_do_not_fit_the_model_name_demo_and_key(tmp_path):
    def shorten(f):
        states = f["data/demo_2/states"][()]
        del f["data/demo_2/states"]
        f["data/demo_2/states"] = states[:, :-3]

    with pytest.raises(RecordedSceneError, match=r"demo 'demo_2', key 'states': shape \(\d+, 42\)"):
        make_env(read_robomimic(copy_fixture(tmp_path, shorten)))


def test_unrecognised_robot_naming_is_a_clear_error(tmp_path, root):
    xml = model(str(root / "models/assets/textures/red.png"))

    def replace(f):
        for d in f["data"]:
            f[f"data/{d}"].attrs["model_file"] = xml
            states = f[f"data/{d}/states"][()]
            del f[f"data/{d}/states"]
            f[f"data/{d}/states"] = states[:, :1]  # time only: the model has no joints

    path = copy_fixture(tmp_path, replace)
    with pytest.raises(NamingError, match="no arm found"):
        make_env(read_robomimic(path), options=_roots(root))


def _roots(root):
    from rocoda_torch.sim.boundary import SimOptions

    return SimOptions(asset_roots=(str(root),))


def test_augment_reports_an_unloadable_model_in_one_line(tmp_path, capsys):
    def poison(f):
        for d in f["data"]:
            f[f"data/{d}"].attrs["model_file"] = model("/etc/hostname")

    path = copy_fixture(tmp_path, poison)
    code = main(["augment", str(path), "--out", str(tmp_path / "out.hdf5"), "--se3", "1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("rocoda: error: ") and len(err.strip().splitlines()) == 1
    assert "outside every asset root" in err and str(path) in err and "demo_0" in err
    assert not (tmp_path / "out.hdf5").exists()


def test_a_file_without_states_serves_its_recorded_frames(tmp_path, robomimic_file):
    from rocoda_torch.datasets import AugmentedDemoDataset

    def drop(f):
        for d in f["data"]:
            del f[f"data/{d}/states"]
            del f[f"data/{d}"].attrs["model_file"]

    path = tmp_path / "real_robot.hdf5"
    path.write_bytes(robomimic_file.read_bytes())
    with h5py.File(path, "a") as f:
        drop(f)
    ds = AugmentedDemoDataset(path, [], cameras=["agentview"], image_size=8, progress=False)
    assert ds.frame_source == "recorded" and ds._env is None
    item = ds[3]
    with h5py.File(path, "r") as f:
        frame = f[f"data/{item['episode']}/obs/agentview_image"][item["t"]]
    assert np.array_equal(
        (item["images"]["agentview"][0] * 255).round().byte().permute(1, 2, 0).numpy(), frame
    )
    assert json.loads(json.dumps(ds.meta.env_args))["env_name"] == "Lift"


def test_demos_whose_models_differ_in_structure_are_refused(tmp_path):
    def extra_body(f):
        xml = f["data/demo_1"].attrs["model_file"]
        xml = xml.decode() if isinstance(xml, bytes) else xml
        f["data/demo_1"].attrs["model_file"] = xml.replace(
            "<worldbody>",
            '<worldbody><body name="intruder" pos="0 0 2"><freejoint/><geom size="0.01"/></body>',
            1,
        )

    with pytest.raises(
        RecordedSceneError, match=r"demo 'demo_1', attribute model_file: its model has another"
    ):
        make_env(read_robomimic(copy_fixture(tmp_path, extra_body)))
