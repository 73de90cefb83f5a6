"""What a built-in task declares: its model, entities, placement ranges, signals, success and expert."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from ..env import ControlledEnv
from ..expert import Expert
from ..mjcf import TABLE_TOP
from ..scene import Scene


@dataclass(frozen=True)
class Placement:
    """Where an object may start: a box of table positions, a yaw range, the height of its centre."""

    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float] = (-math.pi, math.pi)
    z: float = 0.02  # centre height above the table top
    radius: float = 0.03  # footprint radius for keeping objects apart

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array([rng.uniform(*self.x), rng.uniform(*self.y), TABLE_TOP + self.z])
        yaw = rng.uniform(*self.yaw)
        quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        return pos, quat


@dataclass(frozen=True)
class Subtask:
    """One step of an arm's part of the task: it ends when `signal` first turns on (the last may have no
    signal and end with the demo); `target` is the object whose frame the motion is relative to. Subtasks
    of different arms with the same `sync` label are one coordinated subtask (a handover): they start
    together and move with one transform."""

    arm: str
    signal: str | None
    target: str | None
    sync: str | None = None


class Task(ABC):
    name: str = ""
    arms: dict[str, str] = {}
    objects: tuple[str, ...] = ()
    fixtures: tuple[str, ...] = ("table",)
    cameras: tuple[str, ...] = ()
    horizon: int = 400
    colour_is_causal: bool = False
    # Rotational symmetry of objects about their own z axis: n-fold (a cube: 4), 0 for any angle (a
    # cylinder); objects not named have none. Retargeting moves a path with the least rotation that maps
    # the source object onto the new one.
    symmetries: dict[str, int | str] = {}
    subtasks: tuple[Subtask, ...] = ()
    # When the task's success is exactly "all of these signals are on", loops that already read the
    # signals every step get success from them instead of checking the scene a second time.
    success_signals: tuple[str, ...] = ()

    @abstractmethod
    def build_xml(self) -> str:
        """The complete MJCF model."""

    @abstractmethod
    def placements(self) -> dict[str, Placement]:
        """Initial placement range of every object placed at random."""

    @abstractmethod
    def signals(self, scene: Scene) -> dict[str, bool]:
        """Subtask signals at the current state (MimicGen's subtask_term_signals)."""

    @abstractmethod
    def success(self, scene: Scene) -> bool:
        """Whether the task is done at the current state."""

    @abstractmethod
    def make_expert(self, env: ControlledEnv, rng: np.random.Generator) -> Expert:
        """A scripted policy for one episode starting from the env's current state."""

    def place_objects(self, scene: Scene, rng: np.random.Generator, max_tries: int = 1000) -> None:
        """Draw object poses from the placement ranges with their footprints apart (rejection sampling)."""
        ranges = self.placements()
        for _ in range(max_tries):
            drawn = {name: r.sample(rng) for name, r in ranges.items()}
            if _separated(drawn, ranges):
                break
        else:
            raise RuntimeError(f"task {self.name!r}: could not place objects apart in {max_tries} draws")
        for name, (pos, quat) in drawn.items():
            scene.set_object_pose(name, pos, quat)

    def config(self) -> dict:
        """The constructor arguments that make this variant (recorded in env_args to rebuild it)."""
        return {}

    def signal_names(self) -> tuple[str, ...]:
        return tuple(s.signal for s in self.subtasks if s.signal is not None)


class PlacementVariants:
    """A task with MimicGen-style placement ranges: `placement="D0"` (the default, the narrow ranges) or
    "D1" (wider), recorded in its config so a dataset rebuilds the same variant."""

    VARIANTS = ("D0", "D1")

    def __init__(self, placement: str = "D0") -> None:
        if placement not in self.VARIANTS:
            raise ValueError(f"placement must be one of {list(self.VARIANTS)}, got {placement!r}")
        self.placement = placement

    def config(self) -> dict:
        return {"placement": self.placement}


def _separated(drawn: dict, ranges: dict[str, Placement]) -> bool:
    names = list(drawn)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            gap = np.linalg.norm(drawn[a][0][:2] - drawn[b][0][:2])
            if gap < ranges[a].radius + ranges[b].radius:
                return False
    return True
