"""Sample-stage transforms (per item and batched with kornia): shapes, parameter sharing, randomness."""

from __future__ import annotations

import types

import pytest
import torch
from torchvision import tv_tensors

from rocoda_torch.transforms.batched import (
    BatchedAugment,
    BatchedChannelPermutation,
    BatchedColorJitter,
    BatchedGaussianBlur,
    BatchedProprioNoise,
    BatchedResizeCrop,
    to_batched,
)
from rocoda_torch.transforms.compose import Compose
from rocoda_torch.transforms.sample import (
    ChannelPermutation,
    ColorJitter,
    GaussianBlur,
    ProprioNoise,
    ResizeCrop,
    shift_hue,
)

T_OBS, H, W = 3, 32, 32
CAMERAS = ("agentview", "wrist")


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def frame(seed: int = 1, lo: float = 0.0, hi: float = 1.0) -> torch.Tensor:
    """A random (3, H, W) picture with distinct channels, values in [lo, hi]."""
    return lo + (hi - lo) * torch.rand(3, H, W, generator=gen(seed))


def make_item(seed: int = 0, lo: float = 0.0, hi: float = 1.0, obs_steps: int = T_OBS) -> dict:
    """An item whose frames are identical in time and whose cameras are identical to each other."""
    stack = frame(lo=lo, hi=hi).expand(T_OBS, 3, H, W).clone()
    return {
        "images": {name: tv_tensors.Image(stack.clone()) for name in CAMERAS},
        "obs": {
            "robot0_eef_pos": torch.zeros(obs_steps, 3),
            "robot0_joint_pos": torch.zeros(obs_steps, 7),
            "object": torch.zeros(obs_steps, 10),
        },
        "actions": torch.rand(8, 7, generator=gen(5)),
        "obs_is_pad": torch.zeros(T_OBS, dtype=torch.bool),
        "action_is_pad": torch.zeros(8, dtype=torch.bool),
        "index": 4,
        "episode": "demo_0",
        "generator": gen(seed),
    }


def make_batch(batch_size: int = 6, lo: float = 0.0, hi: float = 1.0) -> dict:
    """A collated batch: every sample, frame and camera holds the same picture."""
    images = frame(lo=lo, hi=hi).expand(batch_size, T_OBS, 3, H, W).clone()
    return {
        "images": {name: images.clone() for name in CAMERAS},
        "obs": {
            "robot0_eef_pos": torch.zeros(batch_size, T_OBS, 3),
            "object": torch.zeros(batch_size, T_OBS, 4),
        },
        "actions": torch.rand(batch_size, 8, 7, generator=gen(5)),
    }


def frames_equal(stack: torch.Tensor) -> bool:
    return all(torch.equal(stack[0], stack[t]) for t in range(1, stack.shape[0]))


def hf_energy(x: torch.Tensor) -> float:
    """Energy of neighbouring-pixel differences: high-frequency content."""
    return float((x.diff(dim=-1) ** 2).sum() + (x.diff(dim=-2) ** 2).sum())


# Settings that always change a picture (a full-image crop or the identity permutation would not).
CHANGING = {
    "crop": lambda **kw: ResizeCrop(scale=(0.5, 0.8), **kw),
    "jitter": lambda **kw: ColorJitter(**kw),
    "blur": lambda **kw: GaussianBlur(sigma=(1.0, 2.0), **kw),
}


# ---- per-item transforms ----------------------------------------------------------------------------


def test_all_are_sample_stage_and_compose_keeps_them():
    transforms = [ResizeCrop(), ColorJitter(), ProprioNoise(), ChannelPermutation(), GaussianBlur()]
    assert all(t.stage == "sample" for t in transforms)
    assert Compose(transforms).of_stage("sample") == transforms
    # Batched ones run after collation, never inside the Dataset.
    with pytest.raises(ValueError, match="stage"):
        Compose([BatchedResizeCrop()])


def test_resize_crop_keeps_shape_by_default_and_resizes_to_size():
    item = make_item()
    out = ResizeCrop()(item)
    for name in CAMERAS:
        assert out["images"][name].shape == (T_OBS, 3, H, W)
        assert isinstance(out["images"][name], tv_tensors.Image)
        assert out["images"][name].dtype == torch.float32
    out = ResizeCrop(size=(24, 20))(make_item())
    assert out["images"]["wrist"].shape == (T_OBS, 3, 24, 20)


def test_resize_crop_box_covers_the_requested_area():
    crop = ResizeCrop(scale=(0.5, 0.8))
    for seed in range(10):
        crop(make_item(seed))
        box = crop.last_params["cameras"]["agentview"]
        area = box["height"] * box["width"] / (H * W)
        assert 0.45 <= area <= 0.85
        assert box["height"] == box["width"]  # ratio (1, 1) on a square output: no stretching
        assert 0 <= box["top"] <= H - box["height"] and 0 <= box["left"] <= W - box["width"]


@pytest.mark.parametrize("name", sorted(CHANGING))
def test_params_shared_across_frames_and_image_changes(name):
    item = make_item()
    out = CHANGING[name]()(item)
    for camera in CAMERAS:
        result = out["images"][camera]
        assert frames_equal(result)
        assert not torch.equal(result, item["images"][camera])


@pytest.mark.parametrize("name", sorted(CHANGING))
def test_cameras_independent_by_default_and_shared_on_request(name):
    transform = CHANGING[name]()
    out = transform(make_item())
    assert not torch.equal(out["images"]["agentview"], out["images"]["wrist"])
    assert transform.last_params["cameras"]["agentview"] != transform.last_params["cameras"]["wrist"]

    shared = CHANGING[name](share_across_cameras=True)
    out = shared(make_item())
    assert torch.equal(out["images"]["agentview"], out["images"]["wrist"])
    assert not torch.equal(out["images"]["agentview"], make_item()["images"]["agentview"])


def test_cameras_argument_restricts_the_cameras_touched():
    item = make_item()
    out = ColorJitter(cameras=["wrist"])(item)
    assert torch.equal(out["images"]["agentview"], item["images"]["agentview"])
    assert not torch.equal(out["images"]["wrist"], item["images"]["wrist"])
    with pytest.raises(KeyError, match="front"):
        ColorJitter(cameras=["front"])(make_item())


def test_shared_crop_needs_equal_image_sizes():
    item = make_item()
    item["images"]["wrist"] = tv_tensors.Image(torch.rand(T_OBS, 3, 16, 16))
    with pytest.raises(ValueError, match="equal image sizes"):
        ResizeCrop(share_across_cameras=True)(item)


@pytest.mark.parametrize(
    "jitter",
    [
        ColorJitter(enabled=False),
        ColorJitter.for_task(True),
        ColorJitter.for_task(types.SimpleNamespace(colour_is_causal=True)),
        ColorJitter.for_task("stack_three"),  # Three Block Stack: colour is causal
    ],
)
def test_disabled_colour_jitter_is_bit_identical(jitter):
    assert not jitter.enabled
    item = make_item()
    out = jitter(item)
    for camera in CAMERAS:
        assert torch.equal(out["images"][camera], item["images"][camera])


def test_for_task_keeps_jitter_on_when_colour_is_not_causal():
    jitter = ColorJitter.for_task(types.SimpleNamespace(colour_is_causal=False), brightness=0.5)
    assert jitter.enabled and jitter.brightness == (0.5, 1.5)
    assert ColorJitter.for_task("pick_place").enabled


def test_brightness_only_jitter_scales_mean_within_range():
    item = make_item(lo=0.2, hi=0.6)  # far from 0 and 1: no clipping
    jitter = ColorJitter(brightness=0.2, contrast=0, saturation=0, hue=0)
    for seed in range(5):
        item["generator"] = gen(seed)
        out = jitter(item)
        factor = jitter.last_params["cameras"]["wrist"]["brightness"]
        ratio = out["images"]["wrist"].mean() / item["images"]["wrist"].mean()
        assert 0.8 <= ratio <= 1.2
        assert ratio == pytest.approx(factor, rel=1e-4)


def test_channel_permutation_permutes_channels():
    item = make_item()
    permutation = ChannelPermutation()
    seen = set()
    for seed in range(12):
        item["generator"] = gen(seed)
        out = permutation(item)
        order = permutation.last_params["cameras"]["agentview"]["permutation"]
        seen.add(tuple(order))
        source, result = item["images"]["agentview"], out["images"]["agentview"]
        assert torch.equal(result, source[:, order])
        means_in = sorted(source.mean(dim=(0, 2, 3)).tolist())
        means_out = sorted(result.mean(dim=(0, 2, 3)).tolist())
        assert means_in == pytest.approx(means_out)
    assert len(seen) > 1
    # p = 0 never permutes.
    assert torch.equal(
        ChannelPermutation(p=0.0)(make_item())["images"]["wrist"], make_item()["images"]["wrist"]
    )


def test_gaussian_blur_reduces_high_frequency_energy():
    item = make_item()
    out = GaussianBlur(sigma=1.0)(item)
    assert hf_energy(out["images"]["agentview"]) < 0.3 * hf_energy(item["images"]["agentview"])
    # Mean brightness is kept: blur only moves energy between frequencies.
    assert out["images"]["agentview"].mean() == pytest.approx(
        float(item["images"]["agentview"].mean()), abs=1e-3
    )


def test_proprio_noise_touches_only_the_chosen_obs():
    item = make_item()
    out = ProprioNoise(std=0.05)(item)
    for camera in CAMERAS:
        assert torch.equal(out["images"][camera], item["images"][camera])
    assert torch.equal(out["actions"], item["actions"])
    assert torch.equal(out["obs"]["object"], item["obs"]["object"])  # not proprioception
    assert not torch.equal(out["obs"]["robot0_eef_pos"], item["obs"]["robot0_eef_pos"])
    assert not torch.equal(out["obs"]["robot0_joint_pos"], item["obs"]["robot0_joint_pos"])
    assert out["index"] == item["index"] and out["episode"] == item["episode"]

    out = ProprioNoise(std=0.05, keys=["robot0_joint_pos"])(make_item())
    assert torch.equal(out["obs"]["robot0_eef_pos"], item["obs"]["robot0_eef_pos"])
    assert not torch.equal(out["obs"]["robot0_joint_pos"], item["obs"]["robot0_joint_pos"])


def test_proprio_noise_has_the_requested_std():
    item = make_item(obs_steps=2000)
    out = ProprioNoise(std={"robot0_eef_pos": 0.01, "robot0_joint_pos": 0.1})(item)
    assert float(out["obs"]["robot0_eef_pos"].std()) == pytest.approx(0.01, rel=0.05)
    assert float(out["obs"]["robot0_joint_pos"].std()) == pytest.approx(0.1, rel=0.05)
    assert abs(float(out["obs"]["robot0_joint_pos"].mean())) < 0.01
    with pytest.raises(ValueError, match="no entry"):
        ProprioNoise(std={"robot0_eef_pos": 0.01}, keys=["robot0_joint_pos"])


def pipeline() -> list:
    return [ResizeCrop(), ColorJitter(), GaussianBlur(), ChannelPermutation(), ProprioNoise()]


def run_all(item: dict) -> dict:
    for t in pipeline():
        item = t(item)
    return item


def test_same_seed_same_output_different_seed_different_output():
    first, again, other = run_all(make_item(7)), run_all(make_item(7)), run_all(make_item(8))
    for camera in CAMERAS:
        assert torch.equal(first["images"][camera], again["images"][camera])
        assert not torch.equal(first["images"][camera], other["images"][camera])
    assert torch.equal(first["obs"]["robot0_eef_pos"], again["obs"]["robot0_eef_pos"])
    assert not torch.equal(first["obs"]["robot0_eef_pos"], other["obs"]["robot0_eef_pos"])


@pytest.mark.parametrize(
    "transform", [*pipeline(), ColorJitter(enabled=False)], ids=lambda t: type(t).__name__
)
def test_missing_generator_is_a_clear_error(transform):
    item = make_item()
    del item["generator"]
    with pytest.raises(ValueError, match=r"needs a 'generator'.*AugmentedDemoDataset"):
        transform(item)


@pytest.mark.parametrize("transform", pipeline(), ids=lambda t: type(t).__name__)
def test_replay_and_input_left_untouched(transform):
    item = make_item()
    before = {name: image.clone() for name, image in item["images"].items()}
    obs_before = {k: v.clone() for k, v in item["obs"].items()}
    out = transform(item)
    replay = transform.apply(item, transform.last_params)
    for camera in CAMERAS:
        assert torch.equal(item["images"][camera], before[camera])
        assert torch.equal(replay["images"][camera], out["images"][camera])
    for key, value in obs_before.items():
        assert torch.equal(item["obs"][key], value)
        assert torch.equal(replay["obs"][key], out["obs"][key])
    # sample_params from the same generator state gives the same params.
    params = transform.sample_params(make_item())
    assert repr(params) == repr(transform.last_params)


def test_full_image_crop_returns_new_storage():
    item = make_item()
    out = ResizeCrop(scale=(1.0, 1.0))(item)  # crops the whole image: torchvision returns a view
    image = out["images"]["agentview"]
    assert torch.equal(image, item["images"]["agentview"])
    assert image.untyped_storage().data_ptr() != item["images"]["agentview"].untyped_storage().data_ptr()


# ---- batched (kornia) -------------------------------------------------------------------------------


BATCHED = {
    "crop": lambda **kw: BatchedResizeCrop(scale=(0.5, 0.8), **kw),
    "jitter": lambda **kw: BatchedColorJitter(**kw),
    "blur": lambda **kw: BatchedGaussianBlur(sigma=(1.0, 2.0), **kw),
}


@pytest.mark.parametrize("name", sorted(BATCHED))
def test_batched_per_sample_params_shared_across_frames(name):
    batch = make_batch()
    out, params = BATCHED[name]()(batch, gen(0), return_params=True)
    images = out["images"]["agentview"]
    assert images.shape == batch["images"]["agentview"].shape
    # Identical samples come out different (per-sample params), each sample's frames stay identical.
    assert all(frames_equal(images[b]) for b in range(images.shape[0]))
    assert len({images[b, 0].sum().item() for b in range(images.shape[0])}) == images.shape[0]
    assert not torch.equal(images, batch["images"]["agentview"])
    # The other camera got its own draw.
    assert not torch.equal(images, out["images"]["wrist"])
    camera = params["cameras"]["agentview"]
    assert all(v.shape[0] == images.shape[0] for v in camera.values() if torch.is_tensor(v))


@pytest.mark.parametrize("name", sorted(BATCHED))
def test_batched_same_on_batch_and_shared_cameras(name):
    out = BATCHED[name](same_on_batch=True, share_across_cameras=True)(make_batch(), gen(0))
    images = out["images"]["agentview"]
    assert all(torch.equal(images[0], images[b]) for b in range(images.shape[0]))
    assert torch.equal(images, out["images"]["wrist"])


def test_batched_seeding_replay_and_missing_generator():
    aug = BatchedAugment.from_sample(pipeline())
    batch = make_batch()
    first, params = aug(batch, gen(3), return_params=True)
    assert aug.last_params is params
    again = aug(batch, gen(3))
    other = aug(batch, gen(4))
    replay = aug.apply(batch, params)
    assert len(params) == 5
    for camera in CAMERAS:
        assert torch.equal(first["images"][camera], again["images"][camera])
        assert torch.equal(first["images"][camera], replay["images"][camera])
        assert not torch.equal(first["images"][camera], other["images"][camera])
        assert torch.equal(batch["images"][camera], make_batch()["images"][camera])  # input untouched
    # The generator may also come in the batch.
    assert torch.equal(aug({**batch, "generator": gen(3)})["images"]["wrist"], first["images"]["wrist"])
    with pytest.raises(ValueError, match=r"need a 'generator'"):
        aug(batch)


def test_batched_brightness_agrees_with_per_item_path():
    batch = make_batch(lo=0.2, hi=0.6)
    jitter = BatchedColorJitter(brightness=0.2, contrast=0, saturation=0, hue=0)
    out, params = jitter(batch, gen(0), return_params=True)
    ratio = out["images"]["wrist"].mean(dim=(1, 2, 3, 4)) / batch["images"]["wrist"].mean(dim=(1, 2, 3, 4))
    factors = params["cameras"]["wrist"]["brightness"].float()
    assert ((ratio >= 0.8) & (ratio <= 1.2)).all()
    assert torch.allclose(ratio, factors, rtol=1e-4)
    assert len(set(factors.tolist())) == factors.numel()
    # Same formula as the per-item transform for the same factor.
    item = make_item(lo=0.2, hi=0.6)
    single = ColorJitter(brightness=0.2, contrast=0, saturation=0, hue=0)
    single_params = {"cameras": {"wrist": {**single.sample_params(item)["cameras"]["wrist"]}}}
    single_params["cameras"]["wrist"]["brightness"] = float(factors[0])
    expected = single.apply(item, single_params)["images"]["wrist"]
    assert torch.allclose(out["images"]["wrist"][0], expected, atol=1e-6)


def test_batched_full_jitter_matches_per_item_formulas():
    # With one order and one factor set, kornia's ops and torchvision's give the same picture.
    batch = make_batch(batch_size=2)
    jitter = BatchedColorJitter(same_on_batch=True)
    out, params = jitter(batch, gen(2), return_params=True)
    camera = params["cameras"]["agentview"]
    per_item = {name: float(camera[name][0]) for name in ("brightness", "contrast", "saturation", "hue")}
    per_item["order"] = camera["order"][0].tolist()
    expected = ColorJitter().transform(make_item()["images"]["agentview"], per_item)
    assert torch.allclose(out["images"]["agentview"][0], expected, atol=1e-4)


def test_batched_disabled_jitter_is_bit_identical():
    batch = make_batch()
    for jitter in (BatchedColorJitter(enabled=False), BatchedColorJitter.for_task(True)):
        out = jitter(batch, gen(0))
        assert torch.equal(out["images"]["agentview"], batch["images"]["agentview"])


def test_batched_blur_and_channel_permutation():
    batch = make_batch()
    blurred = BatchedGaussianBlur(sigma=1.0)(batch, gen(0))["images"]["agentview"]
    assert hf_energy(blurred) < 0.3 * hf_energy(batch["images"]["agentview"])

    permute = BatchedChannelPermutation()
    out = permute(batch, gen(0))["images"]["agentview"]
    orders = permute.last_params["cameras"]["agentview"]["permutation"]
    source = batch["images"]["agentview"]
    for b in range(out.shape[0]):
        assert torch.equal(out[b], source[b][:, orders[b]])
        assert sorted(out[b].mean(dim=(0, 2, 3)).tolist()) == pytest.approx(
            sorted(source[b].mean(dim=(0, 2, 3)).tolist())
        )
    assert len({tuple(o.tolist()) for o in orders}) > 1


def test_batched_full_box_crop_is_identity():
    batch = make_batch()
    out = BatchedResizeCrop(scale=(1.0, 1.0))(batch, gen(0))["images"]["agentview"]
    assert torch.allclose(out, batch["images"]["agentview"], atol=1e-5)


def test_batched_proprio_noise():
    batch = make_batch(batch_size=64)
    out = BatchedProprioNoise(std=0.05)(batch, gen(0))
    assert torch.equal(out["images"]["agentview"], batch["images"]["agentview"])
    assert torch.equal(out["actions"], batch["actions"])
    assert torch.equal(out["obs"]["object"], batch["obs"]["object"])
    noise = out["obs"]["robot0_eef_pos"]
    assert noise.shape == (64, T_OBS, 3)
    assert float(noise.std()) == pytest.approx(0.05, rel=0.15)


def test_to_batched_keeps_settings():
    crop = to_batched(ResizeCrop(size=16, scale=(0.6, 0.9), cameras=["wrist"]))
    assert isinstance(crop, BatchedResizeCrop) and crop.size == (16, 16) and crop.cameras == ("wrist",)
    jitter = to_batched(ColorJitter(brightness=0.1, contrast=0, enabled=False))
    assert isinstance(jitter, BatchedColorJitter) and not jitter.enabled and jitter.contrast is None
    out = crop(make_batch(), gen(0))
    assert out["images"]["wrist"].shape == (6, T_OBS, 3, 16, 16)
    assert out["images"]["agentview"].shape == (6, T_OBS, 3, H, W)


def test_shift_hue_is_torchvisions_adjust_hue():
    from torchvision.transforms.v2 import functional as F

    x = torch.rand(4, 3, 16, 16, generator=gen(3))
    x[0, :, :4] = 0.5  # grey: no hue
    x[0, :, 4:8] = 0.0  # black
    x[1, 0, :8] = x[1, 1, :8]  # red and green tie for the maximum
    x[2] = (x[2] * 4).round() / 4  # many ties
    x[3, :, :, :5] = 1.0  # white
    for factor in (-0.5, -0.31, -0.05, 0.0, 0.013, 0.2, 0.5):
        assert torch.allclose(shift_hue(x, factor), F.adjust_hue(x, factor), atol=1e-5), factor
    image = tv_tensors.Image(x)
    assert isinstance(shift_hue(image, 0.1), tv_tensors.Image)
    as_bytes = (x * 255).round().to(torch.uint8)  # other dtypes are torchvision's own
    assert torch.equal(shift_hue(as_bytes, 0.1), F.adjust_hue(as_bytes, 0.1))
    with pytest.raises(ValueError, match="hue factor must be in"):
        shift_hue(x, 0.6)
