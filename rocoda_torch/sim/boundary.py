"""The simulator boundary: one function makes the simulator for a set of episodes.

Every stage that needs physics or pixels (CausalResample, SE3Retarget, the Dataset's rendering) asks
`make_env` and talks to the `ControlledEnv` it returns: state get/set in the source's flat layout, entity
and end-effector poses, contacts, signals and success, rendering of named cameras, action encoding and
stepping. Two implementations:

- a built-in task (`TaskEnv`) when the episodes' `env_args` name one (files `rocoda` itself wrote);
- the recorded model of each demo's `model_file` (`ModelFileEnv`) for robosuite, MimicGen, LIBERO and
  robomimic files.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..episodes import EpisodeSet
from .controller import REFRESH_EVERY
from .env import ControlledEnv
from .scene import Scene
from .task_env import TaskEnv
from .tasks import is_builtin, task_from_env_args


@dataclass(frozen=True)
class SimOptions:
    """How to build the simulator of a recorded dataset (ignored for the built-in tasks): folders its
    assets may be read from (besides ROCODA_ASSET_ROOTS and installed robosuite / LIBERO), and overrides
    of what robosuite's naming would find (`arms`: entity name -> ArmSpec, `objects`: name -> body).
    Picklable, so worker processes build the same simulator."""

    asset_roots: tuple[str, ...] = ()
    arms: dict[str, Any] | None = None
    objects: dict[str, str] | None = None
    # success(scene) -> bool replacing the end configuration learned from the sources (a module-level
    # function, so that worker processes can use it)
    success: Callable[[Scene], bool] | None = None
    # Torque-driven arms: physics substeps between two computations of the operational-space law's
    # matrices (1, the default, recomputes them at every substep, as robosuite does; docs/external.md has
    # the trade-off)
    osc_refresh_every: int = REFRESH_EVERY
    # Rendering only: False leaves out the mirror reflections of reflective materials (robosuite's floor
    # reflects 1 %), which draw the whole scene a second time for every frame; on a software renderer
    # frames come about 2.4x faster, a fifth of a grey level from the full render (docs/external.md).
    reflections: bool = True

    def __post_init__(self) -> None:
        if int(self.osc_refresh_every) < 1:
            raise ValueError(f"SimOptions.osc_refresh_every must be >= 1, got {self.osc_refresh_every!r}")
        if not isinstance(self.reflections, bool):
            raise TypeError(f"SimOptions.reflections must be True or False, got {self.reflections!r}")

    def render_key(self) -> str:
        """What changes the frames but no stage's episodes (so not in `config`): a suffix for the names
        and run keys of rendered frames, empty for the full render."""
        return "" if self.reflections else "_noreflect"

    def config(self) -> dict[str, Any]:
        """What changes a stage's output, JSON-able (stages put it in their cache keys)."""
        return {
            "asset_roots": list(self.asset_roots),
            "arms": {k: dataclasses.asdict(v) for k, v in self.arms.items()} if self.arms else None,
            "objects": self.objects,
            "success": None
            if self.success is None
            else f"{self.success.__module__}.{self.success.__qualname__}",
            "osc_refresh_every": int(self.osc_refresh_every),
        }


def make_env(
    episodes: EpisodeSet, *, action_kind: str | None = None, options: SimOptions | None = None
) -> ControlledEnv:
    """The simulator for `episodes` (see the module docstring); `action_kind` defaults to the episodes'."""
    meta = episodes.meta
    kind = action_kind or meta.action_space.kind
    if is_builtin(meta.env_args):
        return TaskEnv(task_from_env_args(meta.env_args), action_kind=kind)
    from .model_env import ModelFileEnv

    opts = options or SimOptions()
    return ModelFileEnv(
        episodes,
        action_kind=kind,
        asset_roots=list(opts.asset_roots) or None,
        arms=opts.arms,
        objects=opts.objects,
        success=opts.success,
        osc_refresh_every=opts.osc_refresh_every,
        reflections=opts.reflections,
    )


def render_key(options: SimOptions | None) -> str:
    """`SimOptions.render_key` of the options, or of the defaults."""
    return (options or SimOptions()).render_key()


def needs_model_file(episodes: EpisodeSet) -> bool:
    return not is_builtin(episodes.meta.env_args)


__all__ = ["SimOptions", "make_env", "needs_model_file", "render_key"]
