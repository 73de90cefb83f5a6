"""A compact ACT (Zhao et al. 2023, "Learning Fine-Grained Bimanual Manipulation with Low-Cost Hardware"),
sized for CPUs.

- A CVAE encoder (transformer encoder over [CLS, proprio, action chunk]) gives a latent style variable z
  during training; at inference z = 0 (the prior's mean), as in ACT.
- The policy: a transformer encoder over [z, one token per low-dim key, image feature tokens], a
  transformer decoder whose `chunk` learned queries attend to it, and a linear action head.
- Loss: L1 between normalised actions and the prediction over the steps that are not padding, plus
  `kl_weight` (10, as ACT) times the KL divergence of the latent.
- Images: one small conv backbone shared by the cameras (trained from scratch: no pretrained weights can
  be downloaded here), a learned embedding per camera and per feature-map position. ACT uses a ResNet18;
  at 64-84 px on a CPU that costs several times more than everything else together.
- One decoder layer by default: ACT's released code builds several but only the first one's output
  reaches the action head (a known bug); `dec_layers` > 1 stacks real layers.

With `cameras=()` it is the low-dim variant (proprio and object poses as tokens).

`object_offsets`: extra input, one more token holding each object's position minus an end-effector's
(pairs of an `*_eef_pos` key and where an object's position starts in the `object` key; `rocoda train`
fills them in from `"object_offsets": true`). Normalised over the whole dataset, an object's start position
varies little (a coffee pod carried 30 cm to the machine has a y spread four times its start range), and
the policy then under-uses it: measured in docs/results.md.

`object_frames`: extra input, one more token holding points in objects' own frames: every end effector and
every other object, in each object's frame (pairs of a point, an `*_eef_pos` key or where another object's
position starts in `object`, and where the frame object's pose starts; `"object_frames": true`). Where a
piece is to go is fixed in its target's frame (the coffee pod in the machine's holder), so the token reaches
the same value at every placement whatever the target's pose.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from .policy import Normalizer, Policy

OBJECT_KEY = "object"  # the objects' poses (per object: position, quaternion, inner joints)
OFFSETS_KEY = "object_offsets"  # the derived tokens' normaliser keys
FRAMES_KEY = "object_frames"


class ConvBackbone(nn.Module):
    """(N, 3, H, W) in [0, 1] -> (N, d_model, H/16, W/16): four stride-2 convolutions with GroupNorm."""

    def __init__(self, d_model: int, width: int = 32) -> None:
        super().__init__()
        chans = (3, width, 2 * width, 4 * width, d_model)
        layers: list[nn.Module] = []
        for i in range(4):
            k = 5 if i == 0 else 3
            layers += [
                nn.Conv2d(chans[i], chans[i + 1], k, stride=2, padding=k // 2),
                nn.GroupNorm(8, chans[i + 1]),
                nn.ReLU(inplace=True),
            ]
        self.net = nn.Sequential(*layers)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net((images - 0.5) / 0.25)


class KeypointBackbone(nn.Module):
    """(N, 3, H, W) in [0, 1] -> (N, K, d_model): a spatial softmax over K learnt feature maps at a quarter
    of the image's resolution gives each map's expected image position (x, y) in [-1, 1], embedded as one
    token. Robomimic's choice for image policies trained from scratch: the positions a policy needs (where
    the object and the gripper are) come out explicitly instead of being read from a coarse feature grid,
    and are learnt from fewer samples.

    `tokens="per_camera"` embeds a camera's K positions together as one token (robomimic's flat feature
    vector): the transformer then sees 1 token a camera instead of K, which is most of a CPU step's cost."""

    def __init__(
        self, d_model: int, width: int = 32, keypoints: int = 32, tokens: str = "per_keypoint"
    ) -> None:
        super().__init__()
        if tokens not in KEYPOINT_TOKENS:
            raise ValueError(f"keypoint tokens must be one of {list(KEYPOINT_TOKENS)}, got {tokens!r}")
        self.tokens = tokens
        self.net = nn.Sequential(
            nn.Conv2d(3, width, 5, stride=2, padding=2),
            nn.GroupNorm(8, width),
            nn.ReLU(inplace=True),
            nn.Conv2d(width, 2 * width, 3, stride=2, padding=1),
            nn.GroupNorm(8, 2 * width),
            nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, 2 * width, 3, padding=1),
            nn.GroupNorm(8, 2 * width),
            nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, keypoints, 1),
        )
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.embed = nn.Linear(2 if tokens == "per_keypoint" else 2 * keypoints, d_model)

    @property
    def tokens_per_image(self) -> int:
        return self.net[-1].out_channels if self.tokens == "per_keypoint" else 1

    def keypoints(self, images: torch.Tensor) -> torch.Tensor:
        """(N, K, 2): each feature map's expected (x, y), -1 at the left / top edge, +1 at the other."""
        maps = self.net((images - 0.5) / 0.25)
        n, k, h, w = maps.shape
        weights = torch.softmax(maps.flatten(2) / self.log_temperature.exp(), -1).view(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        x = (weights.sum(2) * xs).sum(-1)
        y = (weights.sum(3) * ys).sum(-1)
        return torch.stack((x, y), -1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(N, K, d_model) per keypoint, (N, 1, d_model) per camera."""
        points = self.keypoints(images)
        if self.tokens == "per_camera":
            return self.embed(points.flatten(1))[:, None]
        return self.embed(points)


BACKBONES = ("grid", "keypoints")
KEYPOINT_TOKENS = ("per_keypoint", "per_camera")


def feature_grid(image_size: Sequence[int]) -> tuple[int, int]:
    h, w = image_size
    for _ in range(4):
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


class ACTPolicy(Policy):
    name = "act"

    def __init__(
        self,
        *,
        obs_keys: Sequence[str],
        obs_dims: Mapping[str, int],
        action_dim: int,
        cameras: Sequence[str] = (),
        image_size: Sequence[int] = (64, 64),
        chunk: int = 20,
        d_model: int = 128,
        heads: int = 4,
        enc_layers: int = 2,
        dec_layers: int = 1,
        cvae_layers: int = 2,
        ff_dim: int = 512,
        latent_dim: int = 32,
        dropout: float = 0.1,
        kl_weight: float = 10.0,
        backbone_width: int = 32,
        backbone: str = "grid",
        keypoints: int = 32,
        keypoint_tokens: str = "per_keypoint",
        obs_horizon: int = 1,
        object_offsets: Sequence[Sequence[Any]] = (),
        object_frames: Sequence[Sequence[Any]] = (),
    ) -> None:
        super().__init__(obs_keys=obs_keys, cameras=cameras, chunk=chunk, obs_horizon=obs_horizon)
        if not obs_keys and not cameras:
            raise ValueError("ACTPolicy needs at least one low-dim key or camera")
        self.object_offsets = [(str(key), int(column)) for key, column in object_offsets]
        self.object_frames = [(_point(p), int(column)) for p, column in object_frames]
        derived = {OFFSETS_KEY: self.object_offsets, FRAMES_KEY: self.object_frames}
        for name, pairs in derived.items():
            if name in obs_keys:
                raise ValueError(f"the obs key {name!r} is the name of ACT's derived {name} token")
            needed = {OBJECT_KEY} | {p for p, _ in pairs if isinstance(p, str)} if pairs else set()
            if missing := sorted(needed - set(obs_keys)):
                raise ValueError(f"{name} needs the obs keys {missing} (the policy has {list(obs_keys)})")
        self.derived = {name: pairs for name, pairs in derived.items() if pairs}
        if backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {list(BACKBONES)}, got {backbone!r}")
        self._config = {
            "obs_keys": list(obs_keys),
            "obs_dims": {k: int(obs_dims[k]) for k in obs_keys},
            "action_dim": int(action_dim),
            "cameras": list(cameras),
            "image_size": [int(v) for v in image_size],
            "chunk": int(chunk),
            "d_model": d_model,
            "heads": heads,
            "enc_layers": enc_layers,
            "dec_layers": dec_layers,
            "cvae_layers": cvae_layers,
            "ff_dim": ff_dim,
            "latent_dim": latent_dim,
            "dropout": dropout,
            "kl_weight": kl_weight,
            "backbone_width": backbone_width,
            "backbone": backbone,
            "keypoints": int(keypoints),
            "keypoint_tokens": keypoint_tokens,
            "obs_horizon": obs_horizon,
            "object_offsets": [list(pair) for pair in self.object_offsets],
            "object_frames": [list(pair) for pair in self.object_frames],
        }
        self.action_dim = int(action_dim)
        self.latent_dim = latent_dim
        self.kl_weight = kl_weight
        dims = {**{k: int(obs_dims[k]) for k in obs_keys}, "actions": self.action_dim}
        # The keys that become tokens: the observation keys, then the derived ones.
        self.token_keys = self.obs_keys + tuple(self.derived)
        dims |= {name: 3 * len(pairs) for name, pairs in self.derived.items()}
        self.normalizer = Normalizer(self.token_keys, dims)

        def layer_stack(n: int) -> nn.TransformerEncoder:
            layer = nn.TransformerEncoderLayer(
                d_model, heads, ff_dim, dropout, batch_first=True, norm_first=True
            )
            return nn.TransformerEncoder(layer, n, enable_nested_tensor=False)

        # CVAE encoder: [CLS, key tokens, action tokens].
        self.cvae_cls = nn.Parameter(torch.zeros(1, 1, d_model))
        self.cvae_keys = nn.ModuleDict({_mod(k): nn.Linear(dims[k], d_model) for k in self.token_keys})
        self.cvae_action = nn.Linear(self.action_dim, d_model)
        self.cvae_pos = nn.Parameter(torch.zeros(1, 1 + len(self.token_keys) + self.chunk, d_model))
        self.cvae = layer_stack(cvae_layers)
        self.latent_out = nn.Linear(d_model, 2 * latent_dim)

        # Policy encoder: [z, key tokens, image tokens].
        self.latent_in = nn.Linear(latent_dim, d_model)
        self.key_in = nn.ModuleDict({_mod(k): nn.Linear(dims[k], d_model) for k in self.token_keys})
        self.token_type = nn.Parameter(torch.zeros(1, 1 + len(self.token_keys), d_model))
        if self.cameras:
            if backbone == "grid":
                self.backbone = ConvBackbone(d_model, backbone_width)
                gh, gw = feature_grid(image_size)
                per_camera = gh * gw
            else:
                self.backbone = KeypointBackbone(d_model, backbone_width, keypoints, keypoint_tokens)
                per_camera = self.backbone.tokens_per_image
            self.image_pos = nn.Parameter(torch.zeros(1, len(self.cameras), per_camera, d_model))
        self.encoder = layer_stack(enc_layers)
        dec_layer = nn.TransformerDecoderLayer(
            d_model, heads, ff_dim, dropout, batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(dec_layer, dec_layers, norm=nn.LayerNorm(d_model))
        self.queries = nn.Parameter(torch.zeros(1, self.chunk, d_model))
        self.action_head = nn.Linear(d_model, self.action_dim)
        for p in (self.cvae_cls, self.cvae_pos, self.token_type, self.queries):
            nn.init.normal_(p, std=0.02)
        if self.cameras:
            nn.init.normal_(self.image_pos, std=0.02)

    def config(self) -> dict[str, Any]:
        return dict(self._config)

    # ---- pieces --------------------------------------------------------------------------------------
    def _keys(self, obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Each key's current (last) frame, normalised: (B, D)."""
        out = {}
        for k in self.obs_keys:
            if k not in obs:
                raise KeyError(f"the batch has no observation {k!r} (it has {sorted(obs)})")
            out[k] = self.normalizer.normalize(k, obs[k][:, -1].float())
        if self.derived:
            last = {k: obs[k][:, -1].float() for k in obs}
            for name, pairs in self.derived.items():
                out[name] = self.normalizer.normalize(name, DERIVED[name](last, pairs))
        return out

    def _context(self, batch: Mapping[str, Any], z: torch.Tensor) -> torch.Tensor:
        keys = self._keys(batch["obs"])
        tokens = [self.latent_in(z)[:, None]]
        tokens += [self.key_in[_mod(k)](keys[k])[:, None] for k in self.token_keys]
        context = torch.cat(tokens, 1) + self.token_type
        if self.cameras:
            frames = torch.stack([batch["images"][c][:, -1] for c in self.cameras], 1)  # (B, C, 3, H, W)
            b, c = frames.shape[:2]
            feats = self.backbone(frames.flatten(0, 1).float())  # (B*C, d, h, w) or (B*C, K, d)
            if feats.dim() == 4:
                feats = feats.flatten(2).transpose(1, 2)
            feats = feats.unflatten(0, (b, c))  # (B, C, tokens, d)
            if feats.shape[2] != self.image_pos.shape[2]:
                raise ValueError(
                    f"images of {tuple(frames.shape[-2:])} px give {feats.shape[2]} feature tokens; the "
                    f"policy was built for {self._config['image_size']}"
                )
            context = torch.cat((context, (feats + self.image_pos).flatten(1, 2)), 1)
        return self.encoder(context)

    def _decode(self, memory: torch.Tensor) -> torch.Tensor:
        queries = self.queries.expand(memory.shape[0], -1, -1)
        return self.action_head(self.decoder(queries, memory))

    # ---- the interface -------------------------------------------------------------------------------
    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        actions = self.normalizer.normalize("actions", batch["actions"].float())
        if actions.shape[1] != self.chunk:
            raise ValueError(
                f"the batch's action chunk has {actions.shape[1]} steps, the policy {self.chunk}"
            )
        pad = batch["action_is_pad"].bool()
        keys = self._keys(batch["obs"])
        b = actions.shape[0]
        tokens = [self.cvae_cls.expand(b, -1, -1)]
        tokens += [self.cvae_keys[_mod(k)](keys[k])[:, None] for k in self.token_keys]
        tokens.append(self.cvae_action(actions))
        mask = torch.cat((torch.zeros(b, 1 + len(self.token_keys), dtype=torch.bool), pad.cpu()), 1)
        encoded = self.cvae(
            torch.cat(tokens, 1) + self.cvae_pos, src_key_padding_mask=mask.to(actions.device)
        )
        mu, logvar = self.latent_out(encoded[:, 0]).chunk(2, -1)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        pred = self._decode(self._context(batch, z))
        valid = (~pad).unsqueeze(-1).float()
        l1 = (F.l1_loss(pred, actions, reduction="none") * valid).sum() / (valid.sum() * self.action_dim)
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        loss = l1 + self.kl_weight * kl
        return loss, {"loss": float(loss.detach()), "l1": float(l1.detach()), "kl": float(kl.detach())}

    @torch.no_grad()
    def predict_chunk(self, obs: Mapping[str, Any]) -> torch.Tensor:
        b = (
            next(iter(obs["obs"].values())).shape[0]
            if obs.get("obs")
            else obs["images"][self.cameras[0]].shape[0]
        )
        device = self.queries.device
        z = torch.zeros(b, self.latent_dim, device=device)
        pred = self._decode(self._context(obs, z))
        return self.normalizer.denormalize("actions", pred)


def object_offsets(obs: Mapping[str, Any], pairs: Sequence[tuple[str, int]]):
    """(..., 3 * len(pairs)): for each (eef key, column), the object position at `column` of the `object`
    key minus that end effector's position (tensors or arrays, leading dimensions kept)."""
    parts = [obs[OBJECT_KEY][..., c : c + 3] - obs[key] for key, c in pairs]
    return _array_module(parts[0]).concatenate(parts, -1)


def object_frames(obs: Mapping[str, Any], pairs: Sequence[tuple[str | int, int]]):
    """(..., 3 * len(pairs)): for each (point, frame column), the point (an end effector's position key,
    or the column where an object's position starts in the `object` key) in the frame of the object whose
    pose (position, then quaternion xyzw) starts at the frame column of `object`."""
    poses = obs[OBJECT_KEY]
    parts = []
    for point, c in pairs:
        p = obs[point] if isinstance(point, str) else poses[..., point : point + 3]
        parts.append(_rotate_inverse(poses[..., c + 3 : c + 7], p - poses[..., c : c + 3]))
    return _array_module(parts[0]).concatenate(parts, -1)


DERIVED = {OFFSETS_KEY: object_offsets, FRAMES_KEY: object_frames}


def _rotate_inverse(q_xyzw, v):
    """v rotated by the inverse of the (normalised) quaternions q, xyzw, on numpy arrays or tensors."""
    xp = _array_module(v)
    q = q_xyzw / ((q_xyzw * q_xyzw).sum(-1) ** 0.5)[..., None]
    u, w = -q[..., :3], q[..., 3:]  # the conjugate's vector part

    def cross(a, b):
        a0, a1, a2, b0, b1, b2 = a[..., 0], a[..., 1], a[..., 2], b[..., 0], b[..., 1], b[..., 2]
        return xp.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), -1)

    t = 2 * cross(u, v)
    return v + w * t + cross(u, t)


def _array_module(x):
    if isinstance(x, torch.Tensor):
        return torch
    import numpy as np

    return np


def _point(p: Any) -> str | int:
    # A point of `object_frames`: an end effector's position key, or an object's position column.
    if isinstance(p, str):
        return p
    if isinstance(p, bool) or not isinstance(p, int):
        raise ValueError(f"an object_frames point is an obs key or a column of 'object', got {p!r}")
    return int(p)


def _mod(key: str) -> str:
    # ModuleDict keys may not contain dots.
    return key.replace(".", "_")


__all__ = [
    "BACKBONES",
    "DERIVED",
    "FRAMES_KEY",
    "KEYPOINT_TOKENS",
    "OFFSETS_KEY",
    "ACTPolicy",
    "ConvBackbone",
    "KeypointBackbone",
    "object_frames",
    "object_offsets",
]
