"""Property tests (hypothesis): the SE(3) helpers, the sample-stage transforms and causal specs hold their
contracts on inputs nobody wrote by hand."""

from __future__ import annotations

import itertools
import math
import os

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torchvision import tv_tensors

from rocoda_torch.causal.graphs import CausalGraphs
from rocoda_torch.geometry import axis_angle_to_matrix, invert, pose_matrices
from rocoda_torch.retarget.poses import CUBE_ROTATIONS, interpolate, symmetric_transform, transform_path
from rocoda_torch.transforms import ChannelPermutation, ColorJitter, GaussianBlur, ProprioNoise, ResizeCrop

FUZZ = settings(
    max_examples=int(os.environ.get("ROCODA_FUZZ_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)

finite = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
rotvecs = st.tuples(finite, finite, finite).map(np.array)
positions = st.tuples(finite, finite, finite).map(np.array)


@st.composite
def poses(draw) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(draw(rotvecs))
    T[:3, 3] = draw(positions)
    return T


def angle(R: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))


@FUZZ
@given(poses(), poses())
def test_inverse_and_composition(a, b):
    assert np.allclose(invert(a) @ a, np.eye(4), atol=1e-9)
    assert np.allclose(invert(a @ b), invert(b) @ invert(a), atol=1e-9)
    path = np.stack([a, b])
    assert np.allclose(transform_path(b, transform_path(a, path)), transform_path(b @ a, path), atol=1e-9)


@FUZZ
@given(poses(), poses(), st.integers(1, 40))
def test_interpolation_ends_at_the_end_and_moves_monotonically(a, b, steps):
    path = interpolate(a, b, steps)
    assert path.shape == (steps, 4, 4)
    assert np.allclose(path[-1], b, atol=1e-6)
    for T in path:  # proper rotations all along
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    dist = [np.linalg.norm(T[:3, 3] - a[:3, 3]) for T in path]
    assert all(x <= y + 1e-9 for x, y in itertools.pairwise(dist))
    rot = [angle(a[:3, :3].T @ T[:3, :3]) for T in path]
    assert all(x <= y + 1e-6 for x, y in itertools.pairwise(rot))


@FUZZ
@given(poses(), poses(), st.sampled_from([None, 2, 4, 0, "cube"]))
def test_symmetry_reduction_maps_onto_an_equivalent_pose_with_the_least_rotation(src, new, symmetry):
    T = symmetric_transform(new, src, symmetry)
    moved = T @ src  # where the source object goes: the new pose up to one of its symmetries
    residual = invert(new) @ moved
    assert np.allclose(moved[:3, 3], new[:3, 3], atol=1e-9)
    R = residual[:3, :3]
    if symmetry is None:
        assert np.allclose(R, np.eye(3), atol=1e-6)
    elif symmetry == "cube":
        assert min(np.abs(R - C).max() for C in CUBE_ROTATIONS) < 1e-6
    else:  # a turn about the object's own z axis
        assert np.allclose(R[:, 2], [0, 0, 1], atol=1e-6)
        if symmetry:
            turn = math.atan2(R[1, 0], R[0, 0])
            k = turn / (2 * math.pi / symmetry)
            assert abs(k - round(k)) < 1e-6
    plain = new @ invert(src)
    assert angle(T[:3, :3]) <= angle(plain[:3, :3]) + 1e-6


@FUZZ
@given(st.lists(st.tuples(finite, finite, finite, finite), min_size=1, max_size=5))
def test_pose_matrices_accept_any_nonzero_quaternion_direction(quats):
    q = np.array(quats, dtype=np.float64)
    norms = np.linalg.norm(q, axis=1)
    q = q[norms > 1e-3] / norms[norms > 1e-3, None]
    if not len(q):
        return
    T = pose_matrices(np.zeros((len(q), 3)), q)
    for R in T[:, :3, :3]:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)


# ---- sample-stage transforms ---------------------------------------------------------------------------


@st.composite
def items(draw):
    t_obs = draw(st.integers(1, 3))
    cams = draw(
        st.lists(st.sampled_from(["agentview", "wrist", "side"]), min_size=1, max_size=3, unique=True)
    )
    images = {}
    for c in cams:
        h, w = draw(st.integers(8, 40)), draw(st.integers(8, 40))
        seed = draw(st.integers(0, 2**31 - 1))
        images[c] = tv_tensors.Image(
            torch.rand(t_obs, 3, h, w, generator=torch.Generator().manual_seed(seed))
        )
    dims = draw(st.lists(st.integers(1, 9), min_size=1, max_size=3))
    obs = {f"key{i}": torch.randn(t_obs, d) for i, d in enumerate(dims)}
    return {
        "images": images,
        "obs": obs,
        "actions": torch.randn(4, 7),
        "obs_is_pad": torch.tensor([True] + [False] * (t_obs - 1)),
        "action_is_pad": torch.tensor([False, False, True, True]),
        "index": 0,
        "generator": torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1))),
    }


TRANSFORMS = [
    ResizeCrop(),
    ResizeCrop(size=16, scale=(0.3, 1.0), ratio=(0.75, 1.33)),
    ColorJitter(brightness=0.4, contrast=0.4, saturation=0.4, hue=0.1),
    GaussianBlur(),
    ChannelPermutation(),
    ProprioNoise(0.05),
]


@FUZZ
@given(items(), st.sampled_from(range(len(TRANSFORMS))))
def test_sample_transforms_keep_shapes_dtypes_ranges_and_never_touch_actions_or_masks(item, which):
    t = TRANSFORMS[which]
    before = {k: v.clone() for k, v in item.items() if isinstance(v, torch.Tensor)}
    out = t(dict(item))
    for cam, x in item["images"].items():
        y = out["images"][cam]
        expected = (x.shape[0], 3, *(t.size or x.shape[-2:])) if isinstance(t, ResizeCrop) else x.shape
        assert tuple(y.shape) == tuple(expected) and y.dtype == torch.float32
        assert float(y.min()) >= -1e-6 and float(y.max()) <= 1 + 1e-6
        assert isinstance(y, tv_tensors.Image)
    for k, v in item["obs"].items():
        assert out["obs"][k].shape == v.shape and torch.isfinite(out["obs"][k]).all()
    for k, v in before.items():
        assert torch.equal(out[k], v)  # actions and pad masks


# ---- causal specs --------------------------------------------------------------------------------------

ENTITIES = ("robot0", "cube_red", "cube_green", "table")
leaf = st.one_of(st.sampled_from([*ENTITIES, "nope", ""]), st.integers(-2, 3), st.none(), st.floats(0, 1))
junk = st.recursive(
    leaf,
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(leaf, inner, max_size=2)),
    max_leaves=12,
)


@FUZZ
@given(st.one_of(junk, st.dictionaries(st.sampled_from(["robot0", "robot1", "x"]), junk, max_size=2)))
def test_a_malformed_causal_spec_is_a_clear_error_never_a_crash_inside(spec):
    try:
        graphs = CausalGraphs.declared(spec, ENTITIES, ("robot0",), {"robot0": 2})
    except (ValueError, TypeError) as exc:
        assert "causal spec" in str(exc)
        return
    # Whatever was accepted is a well-formed graph: symmetric, the arm in a group in every phase.
    A = graphs.adjacency["robot0"]
    assert A.shape == (2, len(ENTITIES), len(ENTITIES)) and np.array_equal(A, A.transpose(0, 2, 1))
