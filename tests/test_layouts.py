"""Layout adapters: exact keys, shapes and dtypes per layout, collation, and output_spec == actual output."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import default_collate
from torchvision import tv_tensors

from rocoda_torch.datasets.layouts import LAYOUTS, Spec, make_layout, to_uint8_hwc

T_OBS, T_ACT, H, W, A = 2, 10, 8, 8, 7
CAMERAS = ("agentview", "robot0_eye_in_hand")
STATE = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
STATE_KEYS = tuple(STATE)
D = sum(STATE.values())


def canonical_item(index: int = 5, t_obs: int = T_OBS, t_act: int = T_ACT, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    n_pad = min(3, t_act - 1)  # the window runs past the episode's end; the current action is real
    return {
        # As the Dataset renders them: tv_tensors.Image, so sample-stage v2 transforms see images.
        "images": {c: tv_tensors.Image(torch.rand(t_obs, 3, H, W, generator=g)) for c in CAMERAS},
        "obs": {
            **{k: torch.randn(t_obs, d, generator=g) for k, d in STATE.items()},
            "robot0_joint_pos": torch.randn(t_obs, 7, generator=g),
        },
        "actions": torch.randn(t_act, A, generator=g),
        "obs_is_pad": torch.tensor([t_obs > 1] + [False] * (t_obs - 1)),  # history before the start
        "action_is_pad": torch.tensor([False] * (t_act - n_pad) + [True] * n_pad),
        "index": index,
        "episode": "demo_3",
        "episode_index": 2,  # the Dataset's episode number, not the name's
        "t": 4,
        "generator": g,
    }


def canonical_spec(item: dict) -> dict:
    def spec(x):
        return (tuple(x.shape), x.dtype)

    return {
        "images": {k: spec(v) for k, v in item["images"].items()},
        "obs": {k: spec(v) for k, v in item["obs"].items()},
        **{k: spec(item[k]) for k in ("actions", "obs_is_pad", "action_is_pad")},
        # Metadata are plain values; their entries give a Python type.
        **{k: ((), type(item[k])) for k in ("index", "episode", "episode_index", "t")},
    }


def spec_of(value):
    if isinstance(value, torch.Tensor):
        return Spec(tuple(value.shape), value.dtype)
    if isinstance(value, dict):
        return {k: spec_of(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return tuple(spec_of(v) for v in value)
    return Spec((), type(value))


def layout(name: str, **options):
    return make_layout(name, cameras=CAMERAS, state_keys=STATE_KEYS, **options)


def shapes(d: dict) -> dict:
    return {k: (tuple(v.shape), v.dtype) for k, v in d.items()}


def test_canonical_drops_only_the_generator():
    item = canonical_item()
    out = make_layout("canonical")(item)
    assert set(out) == set(item) - {"generator"}
    assert out["images"] is item["images"] and out["episode"] == "demo_3"
    picked = make_layout("canonical", cameras=["agentview"], state_keys=["robot0_eef_pos"])(item)
    assert list(picked["images"]) == ["agentview"] and list(picked["obs"]) == ["robot0_eef_pos"]
    assert "robot0_joint_pos" in item["obs"]  # the input is not modified


def test_robomimic_keys_shapes_dtypes():
    item = canonical_item()
    out = layout("robomimic")(item)
    assert set(out) == {"obs", "actions"}  # no goal_obs
    assert shapes(out["obs"]) == {
        "robot0_eef_pos": ((T_OBS, 3), torch.float32),
        "robot0_eef_quat": ((T_OBS, 4), torch.float32),
        "robot0_gripper_qpos": ((T_OBS, 2), torch.float32),
        "agentview_image": ((T_OBS, H, W, 3), torch.uint8),
        "robot0_eye_in_hand_image": ((T_OBS, H, W, 3), torch.uint8),
    }
    assert out["actions"] is item["actions"]
    # HWC: pixel (y, x) channel c of frame t is the float input's [t, c, y, x], times 255, rounded.
    img = item["images"]["agentview"]
    expected = (img * 255).round().to(torch.uint8).permute(0, 2, 3, 1)
    assert torch.equal(out["obs"]["agentview_image"], expected)
    assert out["obs"]["agentview_image"][1, 2, 5, 0] == round(float(img[1, 0, 2, 5]) * 255)


def test_uint8_conversion_rounds_to_nearest():
    levels = torch.arange(256, dtype=torch.float32)
    # Within 0.49 of a level either way gives that level: truncation would turn k - 0.49 into k - 1.
    for offset in (-0.49, -0.25, 0.0, 0.25, 0.49):
        x = ((levels + offset).clamp(0, 255) / 255).reshape(1, 1, 256).expand(3, 1, 256)
        got = to_uint8_hwc(x)
        assert got.shape == (1, 256, 3) and got.dtype == torch.uint8
        assert torch.equal(got[0, :, 0].long(), torch.arange(256)), offset
    # Just past half a level rounds up; values outside [0, 1] saturate rather than wrap.
    assert to_uint8_hwc(torch.full((3, 1, 1), 10.51 / 255)).flatten().tolist() == [11, 11, 11]
    assert to_uint8_hwc(torch.tensor([-0.2, 1.3, 1.0]).reshape(3, 1, 1)).flatten().tolist() == [0, 255, 255]


def test_robomimic_pad_mask_is_inverse_of_is_pad():
    item = canonical_item()
    out = layout("robomimic", pad_mask=True)(item)
    assert out["obs"]["pad_mask"].shape == (T_OBS, 1) and out["pad_mask"].shape == (T_ACT, 1)
    assert torch.equal(out["pad_mask"][:, 0], ~item["action_is_pad"])
    assert torch.equal(out["obs"]["pad_mask"][:, 0], ~item["obs_is_pad"])


def test_lerobot_keys_shapes_dtypes():
    item = canonical_item(index=17)
    out = layout("lerobot", fps=10)(item)
    assert shapes(out) == {
        "observation.state": ((T_OBS, D), torch.float32),
        "observation.state_is_pad": ((T_OBS,), torch.bool),
        "observation.images.agentview": ((T_OBS, 3, H, W), torch.float32),
        "observation.images.agentview_is_pad": ((T_OBS,), torch.bool),
        "observation.images.robot0_eye_in_hand": ((T_OBS, 3, H, W), torch.float32),
        "observation.images.robot0_eye_in_hand_is_pad": ((T_OBS,), torch.bool),
        "action": ((T_ACT, A), torch.float32),
        "action_is_pad": ((T_ACT,), torch.bool),
        "timestamp": ((), torch.float32),
        "frame_index": ((), torch.int64),
        "episode_index": ((), torch.int64),
        "index": ((), torch.int64),
        "task_index": ((), torch.int64),
    }
    state = torch.cat([item["obs"][k] for k in STATE_KEYS], dim=-1)
    assert torch.equal(out["observation.state"], state)
    assert torch.equal(out["observation.images.agentview"], item["images"]["agentview"])
    assert torch.equal(out["action_is_pad"], item["action_is_pad"])
    assert torch.equal(out["observation.state_is_pad"], item["obs_is_pad"])
    assert out["timestamp"].item() == pytest.approx(0.4)
    assert (out["frame_index"].item(), out["episode_index"].item(), out["index"].item()) == (4, 2, 17)
    assert out["task_index"].item() == 0


def test_lerobot_single_step_squeeze_episode_indices_and_task():
    item = canonical_item(t_obs=1, t_act=1)
    item["episode"] = "demo_3_cf0"
    lr = layout("lerobot", episode_indices={"demo_3_cf0": 11}, task="lift the cube")
    out = lr(item)
    assert out["observation.state"].shape == (D,)
    assert out["observation.images.agentview"].shape == (3, H, W)
    assert out["action"].shape == (A,)
    assert out["observation.state_is_pad"].shape == (1,) and out["action_is_pad"].shape == (1,)
    assert out["episode_index"].item() == 11 and out["task"] == "lift the cube"
    kept = layout("lerobot", squeeze_single_step=False)(canonical_item(t_obs=1, t_act=1))
    assert kept["observation.state"].shape == (1, D) and kept["action"].shape == (1, A)
    named = canonical_item()
    del named["episode_index"], item["episode_index"]
    assert layout("lerobot")(named)["episode_index"].item() == 3  # from the demo_<N> name
    with pytest.raises(ValueError, match="episode_indices"):
        layout("lerobot")(item)  # not demo_<N>, no mapping, no episode_index
    with pytest.raises(KeyError, match="demo_3"):
        layout("lerobot", episode_indices={})(canonical_item())


def test_act_dict_and_tuple_use_the_last_obs_frame():
    item = canonical_item()
    out = layout("act")(item)
    assert shapes(out) == {
        "image": ((len(CAMERAS), 3, H, W), torch.float32),
        "qpos": ((D,), torch.float32),
        "actions": ((T_ACT, A), torch.float32),
        "is_pad": ((T_ACT,), torch.bool),
    }
    for i, cam in enumerate(CAMERAS):
        assert torch.equal(out["image"][i], item["images"][cam][-1])
    assert torch.equal(out["qpos"], torch.cat([item["obs"][k][-1] for k in STATE_KEYS]))
    assert not torch.equal(out["qpos"], torch.cat([item["obs"][k][0] for k in STATE_KEYS]))
    image, qpos, actions, is_pad = layout("act", as_tuple=True)(item)
    assert torch.equal(image, out["image"]) and torch.equal(qpos, out["qpos"])
    assert torch.equal(actions, item["actions"]) and torch.equal(is_pad, item["action_is_pad"])


def test_diffusion_policy_key_naming():
    item = canonical_item()
    out = layout("diffusion_policy")(item)
    assert set(out) == {"obs", "action"}
    assert shapes(out["obs"]) == {
        "agentview_image": ((T_OBS, 3, H, W), torch.float32),
        "robot0_eye_in_hand_image": ((T_OBS, 3, H, W), torch.float32),
        "robot0_eef_pos": ((T_OBS, 3), torch.float32),
        "robot0_eef_quat": ((T_OBS, 4), torch.float32),
        "robot0_gripper_qpos": ((T_OBS, 2), torch.float32),
    }
    assert torch.equal(out["obs"]["agentview_image"], item["images"]["agentview"])
    assert torch.equal(out["action"], item["actions"])


CASES = [
    ("canonical", {}),
    ("robomimic", {}),
    ("robomimic", {"pad_mask": True}),
    ("lerobot", {}),
    ("lerobot", {"task": "lift"}),
    ("act", {}),
    ("act", {"as_tuple": True}),
    ("diffusion_policy", {}),
]


@pytest.mark.parametrize(("name", "options"), CASES)
def test_default_collate_adds_a_batch_dim(name, options):
    lay = layout(name, **options) if name != "canonical" else make_layout(name)
    batch = default_collate([lay(canonical_item(index=i, seed=i)) for i in range(3)])
    single = spec_of(lay(canonical_item()))

    def check(b, s):
        if isinstance(s, dict):
            assert set(b) == set(s)
            for k in s:
                check(b[k], s[k])
        elif isinstance(s, tuple) and not isinstance(s, Spec):
            for bi, si in zip(b, s, strict=True):
                check(bi, si)
        elif s.dtype is str:
            assert isinstance(b, list) and len(b) == 3
        else:
            assert isinstance(b, torch.Tensor) and b.shape == (3, *s.shape)

    check(batch, single)


@pytest.mark.parametrize(("name", "options"), [*CASES, ("lerobot_single", {})])
def test_output_spec_matches_the_adapted_item(name, options):
    if name == "lerobot_single":
        name, item = "lerobot", canonical_item(t_obs=1, t_act=1)
    else:
        item = canonical_item()
    lay = layout(name, **options) if name != "canonical" else make_layout(name)
    expected = spec_of(lay(item))
    assert lay.output_spec(canonical_spec(item)) == expected


def tensors(value):
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, dict | tuple):
        for v in value.values() if isinstance(value, dict) else value:
            yield from tensors(v)


@pytest.mark.parametrize(("name", "options"), CASES[1:])
def test_framework_layouts_return_plain_tensors(name, options):
    out = layout(name, **options)(canonical_item())
    assert all(type(t) is torch.Tensor for t in tensors(out))  # no tv_tensors.Image leaks through
    canonical = make_layout("canonical")(canonical_item())
    assert isinstance(canonical["images"]["agentview"], tv_tensors.Image)  # canonical keeps them


def test_unknown_layout_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown layout 'bogus'") as err:
        make_layout("bogus", cameras=CAMERAS, state_keys=STATE_KEYS)
    for known in LAYOUTS:
        assert known in str(err.value)
    assert set(LAYOUTS) == {"canonical", "robomimic", "lerobot", "act", "diffusion_policy"}


@pytest.mark.parametrize("name", ["canonical", "robomimic", "lerobot", "act", "diffusion_policy"])
def test_missing_camera_or_state_key_names_it(name):
    item = canonical_item()
    with pytest.raises(KeyError, match="frontview"):
        make_layout(name, cameras=["frontview"], state_keys=STATE_KEYS)(item)
    with pytest.raises(KeyError, match="robot1_eef_pos"):
        make_layout(name, cameras=CAMERAS, state_keys=["robot1_eef_pos"])(item)
    with pytest.raises(KeyError, match="frontview"):  # output_spec checks too, before any data exists
        make_layout(name, cameras=["frontview"], state_keys=STATE_KEYS).output_spec(canonical_spec(item))


def test_bad_construction():
    with pytest.raises(ValueError, match="needs cameras"):
        make_layout("robomimic", state_keys=STATE_KEYS)
    with pytest.raises(TypeError, match="sequence of names"):
        make_layout("act", cameras="agentview", state_keys=STATE_KEYS)
    with pytest.raises(ValueError, match="at least one camera"):
        make_layout("act", cameras=[], state_keys=STATE_KEYS)
    with pytest.raises(ValueError, match="agentview_image"):
        make_layout("diffusion_policy", cameras=["agentview"], state_keys=["agentview_image"])
    with pytest.raises(TypeError):
        make_layout("robomimic", cameras=CAMERAS, state_keys=STATE_KEYS, fps=20)
