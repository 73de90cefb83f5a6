"""`CausalResample`: RoCoDA's counterfactual augmentation as a transform.

The partitions of the state that the acting arm does not depend on in the current causal phase are taken
from other demonstrations in the same phase; every counterfactual is validated in MuJoCo. Two modes:

- `mode="episode"` (stage "episode"): `generate` turns each source episode into `num_per_episode` validated
  counterfactual episodes (draw j of source i seeded by `(seed, i, j)`, so the result is the same for any
  number of worker processes), for the Dataset to cache.
- `mode="online"` (stage "online"): `sample` draws a fresh validated counterfactual of a window of frames
  for every `(seed, epoch, index)`, for the Dataset to render.

`prepare(episodes)` binds the transform to a dataset: it segments phases, builds (or checks) the causal
graphs and raises on a bad spec, before anything is drawn.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ..backends import Backend, Serial, backend_for, run_key
from ..causal.graphs import CausalGraphs, infer_graphs, stateful_entities
from ..causal.output import counterfactual_episode
from ..causal.phases import PhaseTable, segment
from ..causal.resample import GRIPPER_OPENINGS, Counterfactual, CounterfactualSampler, RejectionStats
from ..causal.validate import CounterfactualValidator, Verdict, recorded_penetration
from ..episodes import Episode, EpisodeSet, fingerprint
from ..sim.boundary import SimOptions, make_env
from ..sim.env import ControlledEnv

STREAM = 0xCA05  # random stream id of this transform, so its draws never coincide with another's
# Online mode settles every (source, segment, partition, donor) up front when there are at most this many a
# worker (~11 ms each at 200 pick_place demos: docs/causal.md); larger datasets settle them as they are drawn.
SETTLE_PRECOMPUTE_LIMIT = 20_000
# Fewer settles than this are done in this process even when workers are offered: starting a worker (its
# imports, its simulator, the phases and graphs) takes longer than settling them here.
PARALLEL_SETTLE_MIN = 2_000


class CausalResample:
    def __init__(
        self,
        spec: Mapping[str, Any] | CausalGraphs | None = None,
        *,
        mode: str = "episode",
        num_per_episode: int = 4,
        phases: str = "gripper",
        debounce_steps: int = 3,
        phase_signals: Mapping[str, Sequence[str]] | None = None,
        penetration_tol: float = 1e-3,
        settle_steps: int = 40,
        settle_tol: float = 3e-3,
        max_draws: int = 8,
        donors_per_source: int | None = None,
        include_sources: bool = True,
        sim: SimOptions | None = None,
        validate: bool = True,
        coherent: bool = True,
        gripper: bool = True,
        gripper_openings: str = "same_phase",
        lead: int | None = None,
        finger_lead: int | None = None,
    ) -> None:
        """`validate=False, coherent=False` is the paper's CoDA baseline (Pitis et al. 2020, as RoCoDA
        compares with it): every step's independent partitions are drawn afresh from a random donor at the
        same progress through the same phase, and nothing is checked in MuJoCo, so objects may
        interpenetrate and jump from step to step. Either switch alone is for ablations. `gripper`: the
        paper's gripper factorisation, on by default (not in the CoDA baseline): where an arm touches no
        object for a whole joint segment, its finger opening comes from another demo's same segment too,
        validated to add no contact; its joints and the actions stay the source's. `gripper_openings`:
        where that opening comes from: "same_phase" (a donor's same segment, moving as the donor's did),
        "any_phase" (a donor's opening at any frame, a closing grip while approaching, held still) or
        "range" (drawn uniformly from open to fully closed, held still).

        `donors_per_source`: each source demo takes its partitions from a fixed set of at most this many
        other demos (the same set in every process and epoch), instead of from all of them. An online draw
        settles each (source segment, partition, donor) it meets in MuJoCo once; with hundreds of demos
        nearly every item meets a new one, while with a bounded set they number at most sources x segments
        x partitions x `donors_per_source` and are settled once, up front where few enough.

        `lead` (episode mode): a resampled object, or finger opening, gives way to the source's own state
        this many steps before the source's arm acts on it (touches it, or enters a phase where it
        depends on the arm). A counterfactual episode is cut where an object changes origin, and the
        Dataset pads an action chunk at a cut; without a lead every cut falls on a grasp or a placement,
        so no chunk of a counterfactual item holds one. With a lead of the Dataset's `action_horizon` - 1,
        the items before each grasp show the source's own scene, and their chunks run through it (and on
        past the cuts, where nothing shown from a donor matters to the arm). None, the default: that
        lead in an `AugmentedDemoDataset` (`for_action_horizon`, which sets it on this object: a later
        `generate` of its own keeps the last Dataset's), 0 before any Dataset. Online draws need none:
        each is validated through its own chunk (`through`).

        `finger_lead` (episode mode): the lead for finger openings alone, where it is shorter than the
        lead (None: the lead). An object moved near the arm's path changes what the arm should do for the
        rest of its approach, so it must be back well before the grasp; a closed hand told to open is open
        a step later (the built-in Panda's fingers open fully within one control step), after which the
        source's approach and grasp are valid as recorded. A lead of 19 keeps every narrowed hand out of
        the last 19 steps before the grasp, which is where a missed grasp leaves the hand
        (`benchmarks/regrasp_coverage.py`); a finger lead of a few steps lets the data show a closed hand
        told to open there."""
        if mode not in ("episode", "online"):
            raise ValueError(f"mode must be 'episode' or 'online', got {mode!r}")
        if num_per_episode < 1:
            raise ValueError(f"num_per_episode must be >= 1, got {num_per_episode}")
        self.spec = spec
        self.mode = mode
        self.num_per_episode = num_per_episode
        self.phases = phases
        self.debounce_steps = debounce_steps
        self.phase_signals = dict(phase_signals or {})
        self.penetration_tol = penetration_tol
        self.settle_steps = settle_steps
        self.settle_tol = settle_tol
        self.max_draws = max_draws
        if donors_per_source is not None and (
            isinstance(donors_per_source, bool)
            or not isinstance(donors_per_source, int)
            or donors_per_source < 1
        ):
            raise ValueError(
                f"donors_per_source must be a positive integer or None, got {donors_per_source!r}"
            )
        self.donors_per_source = donors_per_source
        # In a Dataset, the counterfactuals are added to the episodes they were drawn from.
        self.keeps_sources = include_sources
        self.sim = sim  # how to build the simulator of a recorded dataset (asset roots, overrides)
        self.validate = validate
        self.coherent = coherent
        self.gripper = gripper
        if gripper_openings not in GRIPPER_OPENINGS:
            raise ValueError(
                f"gripper_openings must be one of {list(GRIPPER_OPENINGS)}, got {gripper_openings!r}"
            )
        self.gripper_openings = gripper_openings
        if lead is not None and (isinstance(lead, bool) or not isinstance(lead, int) or lead < 0):
            raise ValueError(f"lead must be None or a non-negative integer (steps), got {lead!r}")
        if lead and mode != "episode":
            raise ValueError(
                "lead applies to mode='episode'; an online draw is validated through its item's action "
                "chunk (`through`) instead"
            )
        if finger_lead is not None and (
            isinstance(finger_lead, bool) or not isinstance(finger_lead, int) or finger_lead < 0
        ):
            raise ValueError(
                f"finger_lead must be None or a non-negative integer (steps), got {finger_lead!r}"
            )
        if finger_lead is not None and mode != "episode":
            raise ValueError("finger_lead applies to mode='episode', as lead does")
        self.lead = lead
        self.finger_lead = finger_lead
        self._horizon_lead = 0  # the lead `lead=None` stands for (`for_action_horizon`)
        self._bound: _Bound | None = None
        # Settle verdicts by (source, segment, partition, donor): kept on the transform (and pickled with
        # it) so that DataLoader workers start from what the main process computed.
        self._settles: dict = {}

    @property
    def effective_lead(self) -> int:
        """The lead the episodes are drawn with: `lead`, or where it is None the one the Dataset set."""
        if self.mode != "episode":
            return 0
        return self._horizon_lead if self.lead is None else self.lead

    @property
    def effective_finger_lead(self) -> int:
        """The lead the finger openings are given back with: `finger_lead`, at most the lead."""
        lead = self.effective_lead
        return lead if self.finger_lead is None else min(self.finger_lead, lead)

    def for_action_horizon(self, action_horizon: int) -> CausalResample:
        """Called by the Dataset before it draws: with `lead=None`, episodes are drawn with a lead of
        `action_horizon` - 1, so that every training item's action chunk may hold the source's grasps and
        releases. An explicit `lead` is kept."""
        self._horizon_lead = max(0, int(action_horizon) - 1)
        if self._bound is not None:
            self._bound.sampler.lead = self.effective_lead
        return self

    @property
    def stage(self) -> str:
        return "episode" if self.mode == "episode" else "online"

    def config(self) -> dict[str, Any]:
        """Everything that changes the output (for cache keys and provenance)."""
        spec = self.spec.to_spec() if isinstance(self.spec, CausalGraphs) else self.spec
        return {
            "transform": "CausalResample",
            "spec": spec,
            "mode": self.mode,
            "num_per_episode": self.num_per_episode,
            "phases": self.phases,
            "debounce_steps": self.debounce_steps,
            "phase_signals": self.phase_signals,
            "penetration_tol": self.penetration_tol,
            "settle_steps": self.settle_steps,
            "settle_tol": self.settle_tol,
            "max_draws": self.max_draws,
            "include_sources": self.keeps_sources,
            "output": 3,  # 2: episodes carry their coherent segments; 3: nothing is taken out of a hand
            "validate": self.validate,
            "coherent": self.coherent,
            "gripper": self.gripper,
            "sim": None if self.sim is None else self.sim.config(),
            # Only when set: the caches made before the option existed stay valid.
            **({} if self.donors_per_source is None else {"donors_per_source": self.donors_per_source}),
            **({} if self.gripper_openings == "same_phase" else {"gripper_openings": self.gripper_openings}),
            **({"lead": self.effective_lead} if self.effective_lead else {}),
            **(
                {"finger_lead": self.effective_finger_lead}
                if self.effective_finger_lead != self.effective_lead
                else {}
            ),
            # Inferred graphs are each demo's own (since 2026-12-18; before, their union over the demos).
            **({"graphs": "per_demo"} if self._per_demo_graphs else {}),
        }

    @property
    def _per_demo_graphs(self) -> bool:
        return self.spec is None or (isinstance(self.spec, CausalGraphs) and bool(self.spec.per_episode))

    def __getstate__(self) -> dict[str, Any]:
        # The bound simulator stays in its process; a copy sent to a worker binds itself there.
        return {**self.__dict__, "_bound": None}

    def __repr__(self) -> str:
        spec = "inferred" if self.spec is None else "declared"
        baseline = (
            "" if self.validate and self.coherent else f", validate={self.validate}, coherent={self.coherent}"
        )
        n = self.num_per_episode
        return f"CausalResample(mode={self.mode!r}, spec={spec}, num_per_episode={n}{baseline})"

    # ---- binding -------------------------------------------------------------------------------------
    def prepare(self, episodes: EpisodeSet, env: ControlledEnv | None = None) -> CausalResample:
        """Bind to a dataset: phases, graphs and the sampler. Raises on a spec that does not fit the data."""
        light = episodes.without_frames()
        identity = (
            tuple(light.names),
            tuple(len(e) for e in light),
            float(sum(e.states[0].sum() for e in light)),
        )
        if getattr(self, "_settles_of", None) != identity:  # verdicts of another dataset do not apply
            self._settles, self._settles_of = {}, identity
        self._bound = _Bound(self, light, env)
        return self

    def warm_up(
        self, num_workers: int = 0, backend: Backend | None = None, *, min_parallel: int = PARALLEL_SETTLE_MIN
    ) -> CausalResample:
        """Do once the work every process's draws reuse: settle every (source, segment, partition,
        donor) when there are few enough (`SETTLE_PRECOMPUTE_LIMIT` a worker). The verdicts travel with
        the transform to DataLoader workers, forked or spawned. Call after `prepare`.

        With `num_workers` > 1 (or a backend) and at least `min_parallel` settles to do, they are split
        over worker processes, each binding its own simulator; the verdicts are the same as here."""
        bound = self.bound
        runner = backend_for(num_workers, backend)
        keys = bound.sampler.settle_keys() if self.validate else []
        todo = [k for k in keys if k not in self._settles]
        if isinstance(runner, Serial) or len(todo) < min_parallel:
            bound.precompute_settles()
            return self
        workers = getattr(runner, "workers", None) or getattr(runner, "num_cpus", None) or 1
        if len(keys) > SETTLE_PRECOMPUTE_LIMIT * workers:
            return self
        # A few jobs a worker, each a run of keys (one source's keys sit together: its frames once).
        size = max(1, -(-len(todo) // (4 * workers)))
        jobs = [todo[i : i + size] for i in range(0, len(todo), size)]
        plain = self.bound.episodes
        parts = runner.run_jobs(
            (_init_worker, (self, plain)),
            _settle_work,
            jobs,
            key=run_key("CausalResample.settles", self.config(), fingerprint(plain)),
            release=_release_worker,
        )
        for part in parts:
            self._settles.update(part)
        return self

    def settles_json(self) -> str:
        """The settle verdicts known so far, as JSON, with the configuration they hold for."""
        rows = [
            [source, int(seg), sorted(p), donor, v.ok, v.reason, v.detail]
            for (source, seg, p, donor), v in self._settles.items()
        ]
        return json.dumps({"config": self.config(), "verdicts": rows}, default=str)

    def load_settles_json(self, text: str) -> int:
        """Take the verdicts of `settles_json` made with this configuration (after `prepare`); returns
        how many were taken (0 for another configuration). Raises ValueError on a malformed text."""
        try:
            data = json.loads(text)
            if data["config"] != json.loads(json.dumps(self.config(), default=str)):
                return 0
            verdicts = {
                (str(source), int(seg), frozenset(p), str(donor)): Verdict(bool(ok), str(reason), str(detail))
                for source, seg, p, donor, ok, reason, detail in data["verdicts"]
            }
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a settle-verdict file: {type(exc).__name__}: {exc}") from None
        self._settles.update(verdicts)
        return len(verdicts)

    @property
    def bound(self) -> _Bound:
        if self._bound is None:
            raise RuntimeError("CausalResample is not bound to a dataset: call prepare(episodes) first")
        return self._bound

    @property
    def graphs(self) -> CausalGraphs:
        return self.bound.graphs

    @property
    def phase_table(self) -> PhaseTable:
        return self.bound.phases

    @property
    def stats(self) -> RejectionStats:
        return self.bound.sampler.stats

    # ---- episode mode --------------------------------------------------------------------------------
    def generate(
        self,
        episodes: EpisodeSet,
        *,
        seed: int = 0,
        num_workers: int = 0,
        progress: Callable[[int], None] | None = None,
        backend: Backend | None = None,
    ) -> tuple[EpisodeSet, RejectionStats]:
        """`num_per_episode` validated counterfactual episodes per comparable source episode, run by
        `backend` (default: a pool of `num_workers` processes, or this process)."""
        if self._bound is None:
            self.prepare(episodes)
        bound = self.bound
        jobs = [
            (seed, i, j)
            for i, name in enumerate(episodes.names)
            if name in bound.phases.comparable
            for j in range(self.num_per_episode)
        ]
        plain = episodes.without_frames()
        runner = backend_for(num_workers, backend)
        pairs = runner.run_jobs(
            (_init_bound, (self, bound)) if isinstance(runner, Serial) else (_init_worker, (self, plain)),
            _work,
            jobs,
            key=run_key("CausalResample", self.config(), seed, fingerprint(plain)),
            progress=(lambda _: progress(1)) if progress else None,
            release=_release_worker,
        )
        stats = RejectionStats()
        results: list[Episode] = []
        for ep, st in pairs:
            results.append(ep)
            stats.merge(st)
        return EpisodeSet(results, episodes.meta), stats

    def __call__(self, episodes: EpisodeSet) -> EpisodeSet:
        return self.generate(episodes)[0]

    # ---- online mode ---------------------------------------------------------------------------------
    def sample(
        self,
        source: str,
        frames: Sequence[int],
        *,
        seed: int,
        epoch: int,
        index: int,
        through: int | None = None,
    ) -> np.ndarray:
        """Counterfactual states (len(frames), S) of frames of one source episode, for item `index` of
        epoch `epoch`: the same arguments give the same states in any process. `through`: the last source
        step of the item's action chunk; the counterfactual is validated at every step up to it (coherent
        draws; CoDA's, every step its own, draw the frames only)."""
        return self.draw(source, frames, seed=seed, epoch=epoch, index=index, through=through).states

    def draw(
        self,
        source: str,
        frames: Sequence[int],
        *,
        seed: int,
        epoch: int,
        index: int,
        through: int | None = None,
    ) -> Counterfactual:
        """The counterfactual behind `sample`: its frames' states, the partitions resampled and their
        donors, and (with `through`) every step it was validated at, with its states there."""
        rng = np.random.default_rng([seed, epoch, index, STREAM])
        return self.bound.sampler.window(source, frames, rng, through=through)


def contradictions(declared: CausalGraphs, inferred: CausalGraphs) -> list[str]:
    """Where the demos' contacts contradict a declared graph: an entity the arm's contacts reach in a
    phase (the inferred group) that the declaration puts outside the arm's group, so it would be resampled
    while the arm works with it."""
    out = []
    for arm in declared.arms:
        for k in range(min(declared.phase_counts[arm], inferred.phase_counts[arm])):
            mine = next(g for g in declared.arm_groups(arm, k) if arm in g)
            seen = next(g for g in inferred.arm_groups(arm, k) if arm in g)
            for e in sorted(seen - mine):
                out.append(
                    f"causal spec, {arm} phase {k}: the demos show {arm} in contact with {e} (directly or "
                    f"through what it holds), declared independent of it"
                )
    return out


class _Bound:
    """A CausalResample bound to one dataset and one simulator scene (one per process)."""

    def __init__(self, transform: CausalResample, episodes: EpisodeSet, env: ControlledEnv | None) -> None:
        self.transform = transform
        self.env = env or make_env(episodes, options=transform.sim)
        # The simulator says what the entities are (a recorded file's metadata may not name its arms).
        meta = dataclasses.replace(episodes.meta, entities=self.env.scene.entities)
        episodes = EpisodeSet(list(episodes), meta, path=episodes.path)
        self.episodes = episodes
        t = transform
        self.phases = segment(
            episodes, source=t.phases, min_steps=t.debounce_steps, signals=t.phase_signals or None
        )
        self.contradictions: list[str] = []  # of a declared graph by the demos' contacts
        if isinstance(t.spec, CausalGraphs):
            self.graphs = t.spec
        elif t.spec is None:
            self.graphs = infer_graphs(episodes, self.phases, self.env.scene)
        else:
            self._check_phases_have_data()
            self.graphs = CausalGraphs.declared(
                t.spec, stateful_entities(episodes.meta), self.phases.arms, self.phases.counts
            )
            self.contradictions = contradictions(
                self.graphs, infer_graphs(episodes, self.phases, self.env.scene)
            )
            for line in self.contradictions:
                warnings.warn(f"{episodes.path or 'episodes'}: {line}", stacklevel=3)
        # A counterfactual may sink into fixtures as deep as the recorded data does, no deeper.
        self.penetration_tol = max(t.penetration_tol, recorded_penetration(self.env.scene, episodes))
        validator = CounterfactualValidator(
            self.env.scene,
            penetration_tol=self.penetration_tol,
            settle_steps=t.settle_steps,
            settle_tol=t.settle_tol,
        )
        self.sampler = CounterfactualSampler(
            episodes,
            self.phases,
            self.graphs,
            self.env.scene,
            validator if t.validate else None,
            max_draws=t.max_draws,
            donors_per_source=t.donors_per_source,
            coherent=t.coherent,
            gripper=t.gripper and t.coherent and t.validate,
            gripper_openings=t.gripper_openings,
            settle_cache=t._settles,
            lead=t.effective_lead,
            finger_lead=t.finger_lead,
        )

    def precompute_settles(self, limit: int = SETTLE_PRECOMPUTE_LIMIT) -> int:
        return self.sampler.precompute_settles(limit) if self.transform.validate else 0

    def _check_phases_have_data(self) -> None:
        for arm, n in self.phases.counts.items():
            if n == 0:
                raise ValueError(f"{self.episodes.path or 'episodes'}: arm {arm!r} has no phases with data")

    def draw_episode(self, seed: int, i: int, j: int) -> tuple[Episode, RejectionStats]:
        source = self.episodes[i]
        before = self.sampler.stats
        self.sampler.stats = RejectionStats()
        rng = np.random.default_rng([seed, i, j, STREAM])
        cf = self.sampler.episode(source.name, rng)
        stats, self.sampler.stats = self.sampler.stats, before
        before.merge(stats)
        ep = counterfactual_episode(
            source,
            cf,
            self.env,
            self.phases,
            name=f"{source.name}_cf{j}",
            augmentation="CausalResample",
            params={"draw": j, "source_index": i},
            seed=seed,
        )
        return ep, stats


_worker: _Bound | None = None


def _init_bound(transform: CausalResample, bound: _Bound) -> None:
    """In this process: draw with the transform's own binding (no second simulator)."""
    global _worker
    _worker = bound


def _init_worker(transform: CausalResample, episodes: EpisodeSet) -> None:
    global _worker
    os.environ.setdefault("MUJOCO_GL", "egl")
    _worker = _Bound(transform, episodes, None)


def _release_worker() -> None:
    global _worker
    _worker = None


def _work(args: tuple[int, int, int]) -> tuple[Episode, RejectionStats]:
    assert _worker is not None
    return _worker.draw_episode(*args)


def _settle_work(keys: list) -> dict:
    """The settle verdicts of a run of (source, segment, partition, donor) keys, in a worker."""
    assert _worker is not None
    sampler = _worker.sampler
    return {key: sampler.segment_settles(*key) for key in keys}
