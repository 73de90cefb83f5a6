"""rocoda-torch: counterfactual and SE(3)-equivariant augmentation of robot demonstrations (RoCoDA)."""

import os as _os

# MuJoCo picks its GL backend when first imported: default to headless EGL unless the user chose one.
_os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software rasteriser (llvmpipe) keeps a thread pool that does not survive fork(): a DataLoader
# worker forked after the parent rendered would hang. One render thread per process is as fast at the
# image sizes of behaviour cloning, and the workers give the parallelism.
_os.environ.setdefault("LP_NUM_THREADS", "0")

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
