"""rocoda-torch: counterfactual and SE(3)-equivariant augmentation of robot demonstrations (RoCoDA)."""

import os as _os

# MuJoCo picks its GL backend when first imported: default to headless EGL unless the user chose one.
_os.environ.setdefault("MUJOCO_GL", "egl")

from .episodes import ActionSpace, DatagenInfo, Entity, Episode, EpisodeMeta, EpisodeSet, Provenance

__version__ = "0.1.0"

__all__ = [
    "ActionSpace",
    "DatagenInfo",
    "Entity",
    "Episode",
    "EpisodeMeta",
    "EpisodeSet",
    "Provenance",
    "__version__",
]
