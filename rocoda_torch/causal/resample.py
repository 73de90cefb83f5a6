"""Counterfactual states: the partitions the arms do not touch, taken from other demos in the same phase.

Time is cut into joint segments, the stretches where every arm stays in one phase. A source frame maps to
the donor frame at the same progress through the donor's matching segment (same phase per arm, same
occurrence), so a resampled partition follows the donor's own continuous motion: within a phase nothing
jumps, and across a boundary a partition that is independent on both sides follows the donor across its
own boundary. The arms' states (and anything that depends on them) are never changed.
"""

from __future__ import annotations

import itertools
import zlib
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..episodes import EpisodeSet
from ..sim.scene import Scene
from .graphs import CausalGraphs, Partition
from .phases import PhaseTable
from .validate import CounterfactualValidator, Verdict


@dataclass(frozen=True)
class Segment:
    start: int
    end: int
    phases: tuple[int, ...]
    occurrence: int  # how many earlier segments of the episode had the same phases


def joint_segments(labels: np.ndarray) -> list[Segment]:
    """Maximal runs of constant per-arm phase labels (T, n_arms)."""
    T = len(labels)
    cuts = [0, *(np.flatnonzero(np.any(labels[1:] != labels[:-1], axis=1)) + 1).tolist(), T]
    seen: dict[tuple[int, ...], int] = defaultdict(int)
    out = []
    for s, e in itertools.pairwise(cuts):
        key = tuple(int(x) for x in labels[s])
        out.append(Segment(s, e, key, seen[key]))
        seen[key] += 1
    return out


@dataclass
class Assignment:
    """One resampled partition over a range of source frames, taken from `donor`."""

    partition: tuple[str, ...]
    donor: str
    start: int
    end: int


# Why a donor's partition was not taken: some arm touches it at the rows it would cover.
HELD = "held by an arm"

# Where the gripper factorisation takes a finger opening from (see `CounterfactualSampler._opening`).
GRIPPER_OPENINGS = ("same_phase", "any_phase", "range")


@dataclass
class Counterfactual:
    source: str
    frames: np.ndarray  # source frame indices the states are for
    states: np.ndarray  # (len(frames), S)
    assignments: list[Assignment] = field(default_factory=list)
    kept: list[tuple[str, ...]] = field(default_factory=list)  # resampleable, but no donor validated
    # Where each object's state at each row comes from: (demo, frame); demo "" is the source itself.
    origins: dict[str, list[tuple[str, int]]] = field(default_factory=dict)
    # An item's window: every source step it was validated at and its states there (frames to chunk end).
    covered: tuple[np.ndarray, np.ndarray] | None = None
    # Finger openings taken from another demo (gripper factorisation), as Assignments of "<arm>.fingers".
    gripper: list[Assignment] = field(default_factory=list)
    # Episodes drawn with a lead: per row, the last step whose source action is still made without the
    # arm acting on anything taken from a donor at that row (see `CounterfactualSampler._reach`).
    reach: np.ndarray | None = None

    def segments(self) -> np.ndarray:
        """(rows,) int: a new id wherever some object's state stops following one recorded demo's motion
        (it changes demo, or its frame in that demo does not advance by 0, 1 or 2 steps): the cuts where
        a counterfactual's objects would teleport, which training windows must not span."""
        ids = np.zeros(len(self.frames), dtype=np.int64)
        current = 0
        for t in range(1, len(self.frames)):
            for per_row in self.origins.values():
                (d0, f0), (d1, f1) = per_row[t - 1], per_row[t]
                if d0 != d1 or not 0 <= f1 - f0 <= 2:
                    current += 1
                    break
            ids[t] = current
        return ids


@dataclass
class RejectionStats:
    """Donor draws per joint phase: accepted, rejected by reason, and partitions left as in the source."""

    draws: Counter = field(default_factory=Counter)  # phases -> n
    accepted: Counter = field(default_factory=Counter)  # phases -> n
    rejected: Counter = field(default_factory=Counter)  # (phases, reason) -> n
    kept: Counter = field(default_factory=Counter)  # phases -> n

    def rejection_rate(self, phases: tuple[int, ...]) -> float:
        n = self.draws[phases]
        return 0.0 if n == 0 else 1.0 - self.accepted[phases] / n

    def table(self, arms: Sequence[str]) -> list[dict]:
        """One row per joint phase, for reports."""
        return [
            {
                "phases": dict(zip(arms, key, strict=True)),
                "draws": self.draws[key],
                "accepted": self.accepted[key],
                "rejection_rate": round(self.rejection_rate(key), 4),
                "rejected": {reason: n for (k, reason), n in self.rejected.items() if k == key},
                "kept_from_source": self.kept[key],
            }
            for key in sorted(self.draws)
        ]

    def merge(self, other: RejectionStats) -> None:
        self.draws.update(other.draws)
        self.accepted.update(other.accepted)
        self.rejected.update(other.rejected)
        self.kept.update(other.kept)


class CounterfactualSampler:
    """Draws validated counterfactuals of the comparable episodes of a set."""

    def __init__(
        self,
        episodes: EpisodeSet,
        phases: PhaseTable,
        graphs: CausalGraphs,
        scene: Scene,
        validator: CounterfactualValidator | None,
        *,
        max_draws: int = 8,
        donors_per_source: int | None = None,
        coherent: bool = True,
        gripper: bool = False,
        gripper_openings: str = "same_phase",
        settle_cache: dict | None = None,
        lead: int = 0,
        finger_lead: int | None = None,
    ) -> None:
        """`validator=None` accepts every draw unchecked; `coherent=False` draws every step's partitions
        afresh (both together: the CoDA baseline). `gripper`: in joint segments where an arm touches no
        object, its finger opening is taken from another demo's same segment too (the paper's gripper
        factorisation), validated to add no contact of the arm; `gripper_openings` says where the opening
        comes from (`GRIPPER_OPENINGS`). `donors_per_source`: the most donors each source draws from
        (`donors(source)`), None for all the others. `lead` (episodes only): a partition or a finger
        opening taken from a donor gives way to the source's own state this many steps before the
        source's arm acts on it (it touches it, or a phase begins where it depends on the arm), so that
        an action chunk of up to `lead + 1` steps never runs from a resampled state into the source's
        grasp or placement (see `episode`). `finger_lead`: a shorter lead for the finger openings alone
        (None: `lead`; one longer than `lead` is cut to it): a hand opens in a step or two when told to,
        so the source's actions stay valid from a closed hand until much nearer its grasp than from a
        moved cube."""
        if isinstance(lead, bool) or not isinstance(lead, int) or lead < 0:
            raise ValueError(f"lead must be a non-negative integer (steps), got {lead!r}")
        if finger_lead is not None and (
            isinstance(finger_lead, bool) or not isinstance(finger_lead, int) or finger_lead < 0
        ):
            raise ValueError(
                f"finger_lead must be None or a non-negative integer (steps), got {finger_lead!r}"
            )
        self.lead = lead
        self.finger_lead = finger_lead
        if gripper_openings not in GRIPPER_OPENINGS:
            raise ValueError(
                f"gripper_openings must be one of {list(GRIPPER_OPENINGS)}, got {gripper_openings!r}"
            )
        self.graphs, self.scene, self.validator, self.max_draws = graphs, scene, validator, max_draws
        self.coherent = coherent
        self.gripper = gripper
        self.gripper_openings = gripper_openings
        self.names = phases.comparable
        if len(self.names) < 2:
            raise ValueError(
                f"counterfactual resampling needs at least two comparable demos, got {len(self.names)}"
                + (f"\n{phases.report()}" if phases.excluded else "")
            )
        self.states = {n: np.asarray(episodes[n].states, dtype=np.float64) for n in self.names}
        self._donors = {n: _donor_set(n, self.names, donors_per_source) for n in self.names}
        self.segments = {n: joint_segments(phases.labels(n)) for n in self.names}
        self.frame_segment = {n: _frame_index(segs) for n, segs in self.segments.items()}
        self.by_key = {n: {(s.phases, s.occurrence): s for s in segs} for n, segs in self.segments.items()}
        self.stats = RejectionStats()
        m = scene.model
        self._slices = {}
        for name in scene.object_names:
            # An articulated object's inner joints (a lid's hinge) travel with its pose.
            self._slices[name] = scene.object_state_index(name)
        self._entity_index = {e.name: i for i, e in enumerate(scene.entities)}
        self._fingers: dict[str, np.ndarray] = {}  # per arm: state columns of finger positions, velocities
        self._finger_span: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # per arm: fingers open, closed
        self._free: dict[str, dict[str, np.ndarray]] = {}
        self._held_cache: dict[str, np.ndarray] = {}  # demo -> (T, entities): touched by an arm
        if gripper:
            for arm, spec in scene.arm_specs.items():
                ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in spec.fingers]
                q = [1 + int(m.jnt_qposadr[j]) for j in ids]
                v = [1 + m.nq + int(m.jnt_dofadr[j]) for j in ids]
                self._fingers[arm] = np.array(q + v, dtype=np.int64)
                # From open (as every demo starts) to the end of the joint range away from it: closed.
                opened = np.median([self.states[n][0, q] for n in self.names], axis=0)
                ends = m.jnt_range[ids]
                far = np.where(
                    np.abs(ends[:, 0] - opened) > np.abs(ends[:, 1] - opened), ends[:, 0], ends[:, 1]
                )
                self._finger_span[arm] = (opened, far)
            # Per source step: whether each arm touches an object (its finger opening then matters).
            objects = np.array([e.kind == "object" for e in scene.entities])
            for n in self.names:
                contacts = self._arm_contacts(n)
                self._held_cache[n] = contacts.any(axis=1)
                self._free[n] = {
                    arm: ~contacts[:, i][:, objects].any(axis=1) for i, arm in enumerate(scene.arm_specs)
                }
        # Settling is checked once per (source segment, partition, donor), on the segment's first and last
        # frame with only that partition resampled: a pure function of its key, so caching it changes no
        # result, whatever the order of draws or the process.
        # Shared with the transform that owns this sampler, so that verdicts computed in one process (the
        # Dataset's, before its workers start) travel to the others.
        self._resampleable_cache: dict[tuple, list[Partition]] = {}
        self._donor_cache: dict[tuple, list[str]] = {}
        self._own = set(graphs.per_episode)  # demos with graphs of their own (inferred ones)
        self._settle_cache: dict[tuple[str, int, Partition, str], Verdict] = (
            {} if settle_cache is None else settle_cache
        )

    @staticmethod
    def _phase_key(phase_tuples) -> tuple[tuple[int, ...], ...]:
        return tuple(sorted({tuple(p) for p in phase_tuples}))

    def _resampleable(self, source: str, phase_tuples) -> list[Partition]:
        """`graphs.resampleable` in the source demo, once per set of phase combinations (it runs for every
        online item)."""
        key = (source, self._phase_key(phase_tuples))
        if key not in self._resampleable_cache:
            self._resampleable_cache[key] = self.graphs.resampleable(key[1], source)
        return list(self._resampleable_cache[key])

    def donors_for(self, source: str, p: Partition, phase_tuples) -> list[str]:
        """The source's donors in which partition `p` is free over these phases (see `CausalGraphs.free_in`):
        where a donor's own arm touched it, its motion there is the arm's doing, not the partition's own."""
        key = (source, p, self._phase_key(phase_tuples))
        if key not in self._donor_cache:
            self._donor_cache[key] = [
                d for d in self._donors[source] if d not in self._own or self.graphs.free_in(p, key[2], d)
            ]
        return list(self._donor_cache[key])

    def donors(self, source: str) -> list[str]:
        """The demos `source` may take partitions and finger openings from, in the comparable order."""
        return list(self._donors[source])

    # ---- alignment -----------------------------------------------------------------------------------
    def donor_frames(self, source: str, frames: np.ndarray, donor: str) -> np.ndarray | None:
        """The donor frame at the same progress through the same joint segment, or None if the donor has
        no such segment."""
        out = np.empty(len(frames), dtype=np.int64)
        segs = self.segments[source]
        for i, t in enumerate(frames):
            seg = segs[self.frame_segment[source][t]]
            match = self.by_key[donor].get((seg.phases, seg.occurrence))
            if match is None:
                return None
            progress = (t - seg.start) / max(seg.end - 1 - seg.start, 1)
            out[i] = match.start + round(progress * (match.end - 1 - match.start))
        return out

    # ---- drawing -------------------------------------------------------------------------------------
    def window(
        self, source: str, frames: Sequence[int], rng: np.random.Generator, *, through: int | None = None
    ) -> Counterfactual:
        """A counterfactual of the given source frames (a frame stack): the partitions independent in every
        phase the item touches, each from one donor, validated at every frame and settled once. With
        `through` (the last step of the item's action chunk) the counterfactual must hold at every source
        step from the first frame to it, not only at the frames shown: the arm is taught to drive through
        those states. The states returned are the frames'."""
        frames = np.asarray(frames, dtype=np.int64)
        if not self.coherent:
            # CoDA draws every step on its own: a step between the frames would be another counterfactual
            # than theirs, so nothing it could show holds for the item (`through` is moot), and none is drawn.
            through = None
        last = int(frames.max()) if through is None else max(int(frames.max()), int(through))
        rows = np.arange(int(frames.min()), last + 1) if through is not None else frames
        keys = {self.segments[source][self.frame_segment[source][t]].phases for t in rows}
        stat_key = self.segments[source][self.frame_segment[source][frames[-1]]].phases
        cf = Counterfactual(source, rows, self.states[source][rows].copy())
        if self.coherent:
            self._fill(cf, self._resampleable(source, keys), 0, len(rows), rng, stat_key, phase_tuples=keys)
            if self._fingers and len(keys) == 1:  # one joint segment: one donor's finger motion throughout
                self._fill_fingers(cf, 0, len(rows), rng)
        else:
            for r, t in enumerate(rows):
                seg = self.segments[source][self.frame_segment[source][t]]
                parts = self._resampleable(source, [seg.phases])
                self._fill(cf, parts, r, r + 1, rng, seg.phases, phase_tuples=[seg.phases])
        if through is not None:
            picked = frames - rows[0]
            covered = cf.states
            cf = Counterfactual(source, frames, covered[picked], cf.assignments, cf.kept, gripper=cf.gripper)
            cf.covered = (rows, covered)
        return cf

    @property
    def effective_finger_lead(self) -> int:
        """The lead the finger openings are given back with: `finger_lead`, at most `lead`."""
        return self.lead if self.finger_lead is None else min(self.finger_lead, self.lead)

    def episode(self, source: str, rng: np.random.Generator) -> Counterfactual:
        """A whole counterfactual episode, segment by segment (a partition keeps its donor across segments
        when that donor validates, so it moves continuously wherever the method allows)."""
        T = len(self.states[source])
        cf = Counterfactual(source, np.arange(T), self.states[source].copy())
        cf.origins = {name: [("", t) for t in range(T)] for name in self.scene.object_names}
        cf.origins.update({f"{arm}.fingers": [("", t) for t in range(T)] for arm in self._fingers})
        previous: dict[Partition, str] = {}
        independence = self._independence(source) if self.lead and self.coherent else None
        ahead = None
        if independence is not None:
            objects, fingers = independence
            ahead = (
                _all_ahead(objects, self.lead),
                {arm: _all_ahead(free, self.effective_finger_lead) for arm, free in fingers.items()},
            )
        for seg in self.segments[source]:
            parts = self._resampleable(source, [seg.phases])
            key = [seg.phases]
            if not self.coherent:  # every step on its own (CoDA)
                for t in range(seg.start, seg.end):
                    self._fill(cf, parts, t, t + 1, rng, seg.phases, phase_tuples=key)
                continue
            previous = self._fill(
                cf,
                parts,
                seg.start,
                seg.end,
                rng,
                seg.phases,
                phase_tuples=key,
                prefer=previous,
                partial=True,
                allowed=None if ahead is None else ahead[0][seg.start : seg.end],
            )
            self._fill_fingers(
                cf, seg.start, seg.end, rng, partial=True, ahead=None if ahead is None else ahead[1]
            )
        if independence is not None:
            cf.reach = self._reach(cf, *independence)
        return cf

    def _independence(self, source: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Where, in a source episode, each entity's state ((T, entities) bool) and each arm's finger
        opening (arm -> (T,) bool) do not matter to what the arm does.

        An entity is independent at a step when it lies in a partition resampleable in that step's joint
        segment and no arm of the source touches it there; a finger opening, while its arm touches no
        object. With a lead, a donor gives a state at step t only where it stays independent from t to
        t + lead. An item at step t shows the state at t and is taught the source's actions t..t+lead;
        were a cube resampled at t while the arm grasps at t+5, the chunk would run from one scene into
        another's grasp, and the episode would be cut there (the Dataset pads a chunk at a cut), so no
        item's chunk would ever hold the grasp. Given back `lead` steps early, the items before the grasp
        show the source's own scene, whose chunks hold it."""
        T = len(self.states[source])
        independent = np.zeros((T, len(self.scene.entities)), dtype=bool)
        for seg in self.segments[source]:
            for p in self._resampleable(source, [seg.phases]):
                independent[seg.start : seg.end, [self._entity_index[e] for e in p]] = True
        independent &= ~self._held(source)
        return independent, dict(self._free.get(source, {}))

    def _reach(
        self, cf: Counterfactual, independent: np.ndarray, fingers: dict[str, np.ndarray]
    ) -> np.ndarray:
        """(rows,) the last step whose source action an item at each row may be taught: until something
        taken from a donor at that row starts to matter to the arm (past the episode's cuts, which only
        the observation frames must respect: the actions are the source's throughout)."""
        T = len(cf.frames)
        reach = np.full(T, T - 1, dtype=np.int64)
        for name, per_row in cf.origins.items():
            taken = np.array([demo != "" for demo, _ in per_row])
            if not taken.any():
                continue
            arm = name.removesuffix(".fingers")
            mask = fingers[arm] if name != arm else independent[:, self._entity_index[name]]
            reach[taken] = np.minimum(reach[taken], _run_ends(mask)[taken])
        return reach

    def _fill_fingers(
        self,
        cf: Counterfactual,
        seg_lo: int,
        seg_hi: int,
        rng: np.random.Generator,
        *,
        partial: bool = False,
        ahead: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Gripper factorisation over rows lo:hi of one joint segment: for each arm that touches no object
        at any of these source steps, another finger opening (`gripper_openings`), kept only if it gives
        the arm no contact that the counterfactual did not already have. `partial`: an opening held still
        may cover only the longest run of rows where it fits (an episode, whose cuts windows respect; not
        an item's window, whose frames must agree). `ahead` (episodes, `lead`): per arm, the rows where
        its opening may be taken at all; an arm's opening then covers the longest run of them."""
        for arm, idx in self._fingers.items():
            lo, hi = seg_lo, seg_hi
            if not self._free[cf.source][arm][cf.frames[lo:hi]].all():
                continue
            if ahead is not None:
                i, j = _longest_run(ahead[arm][cf.frames[lo:hi]])
                lo, hi = lo + i, lo + j
                if lo == hi:
                    continue
            rows = cf.frames[lo:hi]
            a = self._entity_index[arm]
            for fingers, donor, origin in self._openings(cf.source, arm, rows, rng):
                base = cf.states[lo:hi]
                trial = base.copy()
                trial[:, idx] = fingers
                # The fingers touching each other (a grip closed on air) is no contact with anything else.
                ok = np.array(
                    [
                        self._touches(s, a) - {a} <= self._touches(b, a)
                        for s, b in zip(trial, base, strict=True)
                    ]
                )
                if self.gripper_openings == "same_phase" or not partial:  # all of the rows or none
                    if not ok.all():
                        continue
                    i, j = 0, len(ok)
                else:
                    # An opening held still may fit only part of the segment (no closed grip around the
                    # cube it descends to): the longest run of steps where it adds no contact.
                    i, j = _longest_run(ok)
                if i == j or np.array_equal(trial[i:j], base[i:j]):
                    continue
                cf.states[lo + i : lo + j] = trial[i:j]
                cf.gripper.append(Assignment((f"{arm}.fingers",), donor, int(rows[i]), int(rows[j - 1]) + 1))
                key = f"{arm}.fingers"
                if key in cf.origins:
                    cf.origins[key][lo + i : lo + j] = origin[i:j]
                break

    def _openings(self, source: str, arm: str, rows: np.ndarray, rng: np.random.Generator):
        """Up to `max_draws` candidate finger states for the rows (positions and velocities, a row each),
        with the donor each names and each row's origin.

        same_phase: a donor's fingers at the same progress through the same joint segment (they move as
        the donor's did); any_phase: the opening at one frame of a donor, any phase (a closed grip while
        approaching), held still; range: every finger the same fraction of the way from open (as the demos
        start) to the end of its joint range (closed), drawn uniformly, held still: fully closed included,
        which no demo shows."""
        idx = self._fingers[arm]
        n = len(idx) // 2
        others = self.donors(source)
        if self.gripper_openings == "same_phase":
            for donor in [others[i] for i in rng.permutation(len(others))][: self.max_draws]:
                dframes = self.donor_frames(source, rows, donor)
                if dframes is not None:
                    yield self.states[donor][dframes][:, idx], donor, [(donor, int(f)) for f in dframes]
            return
        still = np.zeros(n)
        for k in range(self.max_draws):
            if self.gripper_openings == "range":
                opened, closed = self._finger_span[arm]
                q = opened + rng.uniform() * (closed - opened)
                yield np.tile(np.concatenate((q, still)), (len(rows), 1)), "range", [("range", k)] * len(rows)
            else:
                donor = others[int(rng.integers(len(others)))]
                f = int(rng.integers(len(self.states[donor])))
                q = self.states[donor][f, idx[:n]]
                yield np.tile(np.concatenate((q, still)), (len(rows), 1)), donor, [(donor, f)] * len(rows)

    def _touches(self, state: np.ndarray, entity: int) -> set[int]:
        """The entities (-1: the world) that `entity` is in contact with at `state`."""
        pairs = self.scene.detect_contacts(state)
        e1, e2 = pairs[:, 0].astype(int), pairs[:, 1].astype(int)
        return set(e2[e1 == entity].tolist()) | set(e1[e2 == entity].tolist())

    def _fill(
        self,
        cf: Counterfactual,
        partitions: list[Partition],
        lo: int,
        hi: int,
        rng: np.random.Generator,
        stat_key: tuple[int, ...],
        *,
        phase_tuples,
        prefer: dict[Partition, str] | None = None,
        partial: bool = False,
        allowed: np.ndarray | None = None,
    ) -> dict[Partition, str]:
        """Resample `partitions` over rows lo:hi of cf.states (in the given phase combinations), validating
        against what is already there.

        A partition is taken from a donor only at rows where no arm touches it, in the source and in the
        donor: a phase that begins at a release starts while the fingers still hold what they let go (the
        graphs count those contacts to the phase before), and replacing it there would take it out of a
        closed hand. Where the source's arm touches it, it is not independent and is left as it is (no
        draw); a donor whose arm touches it there is a rejected draw (`HELD`). `partial` (a whole
        episode's segment): the donor then covers the longest run of free rows, the others keep the
        source's states; otherwise (an item's window, whose frames must agree) every row must be free.
        `allowed` ((hi - lo, entities) bool): where each entity may be taken from a donor at all (`lead`)."""
        # Per row, the partition each entity's state comes from (-1: the source); the last column is the
        # world's.
        labels = np.full((hi - lo, len(self.scene.entities) + 1), -1, dtype=np.int64)
        rows = cf.frames[lo:hi]
        chosen: dict[Partition, str] = {}
        order = rng.permutation(len(partitions))
        for k, p in enumerate(partitions[i] for i in order):
            others = self.donors_for(cf.source, p, phase_tuples)
            candidates = [others[i] for i in rng.permutation(len(others))]
            # The donor this partition had in the previous segment goes first (if it may give it here).
            if prefer and p in prefer and prefer[p] in candidates:
                candidates.remove(prefer[p])
                candidates.insert(0, prefer[p])
            candidates = candidates[: self.max_draws]
            members = [self._entity_index[e] for e in p]
            free_in_source = ~self._held(cf.source)[rows][:, members].any(axis=1)
            if allowed is not None:
                free_in_source &= allowed[:, members].all(axis=1)
            if not (free_in_source.any() if partial else free_in_source.all()):
                continue  # the source's arm holds it here: it is not independent at these rows
            accepted = None
            for donor in candidates:
                self.stats.draws[stat_key] += 1
                dframes = self.donor_frames(cf.source, rows, donor)
                if dframes is None:
                    self.stats.rejected[stat_key, "no matching phase"] += 1
                    continue
                free = free_in_source & ~self._held(donor)[dframes][:, members].any(axis=1)
                i, j = _longest_run(free) if partial else ((0, len(free)) if free.all() else (0, 0))
                if i == j:
                    self.stats.rejected[stat_key, HELD] += 1
                    continue
                trial = cf.states[lo + i : lo + j].copy()
                idx = np.concatenate([self._slices[e] for e in sorted(p)])
                trial[:, idx] = self.states[donor][dframes[i:j]][:, idx]
                labels_k = labels.copy()
                labels_k[i:j, members] = k
                verdict = self._validate(cf.source, rows[i:j], trial, labels_k[i:j], p, donor)
                if verdict.ok:
                    accepted = donor
                    cf.states[lo + i : lo + j] = trial
                    labels = labels_k
                    for e in p:
                        if e in cf.origins:
                            cf.origins[e][lo + i : lo + j] = [(donor, int(f)) for f in dframes[i:j]]
                    break
                self.stats.rejected[stat_key, verdict.reason] += 1
            if accepted is None:
                self.stats.kept[stat_key] += 1
                cf.kept.append(tuple(sorted(p)))
                continue
            self.stats.accepted[stat_key] += 1
            chosen[p] = accepted
            cf.assignments.append(
                Assignment(tuple(sorted(p)), accepted, int(cf.frames[lo + i]), int(cf.frames[lo + j - 1]) + 1)
            )
        return chosen

    def _held(self, demo: str) -> np.ndarray:
        """(T, entities) bool: whether some arm touches each scene entity at each recorded state of a demo
        (computed on first use: collision detection only)."""
        held = self._held_cache.get(demo)
        if held is None:
            held = self._held_cache[demo] = self._arm_contacts(demo).any(axis=1)
        return held

    def _arm_contacts(self, demo: str) -> np.ndarray:
        """(T, arms, entities) bool: which scene entities each arm touches at each recorded state."""
        arms = [self._entity_index[a] for a in self.scene.arm_specs]
        states = self.states[demo]
        out = np.zeros((len(states), len(arms), len(self.scene.entities)), dtype=bool)
        for t, state in enumerate(states):
            pairs = self.scene.detect_contacts(state)
            e1, e2 = pairs[:, 0].astype(int), pairs[:, 1].astype(int)
            for i, a in enumerate(arms):
                for mine, other in ((e1, e2), (e2, e1)):
                    touched = other[(mine == a) & (other >= 0)]
                    out[t, i, touched] = True
        for i, a in enumerate(arms):
            out[:, i, a] = False  # an arm's fingers touching each other hold nothing
        return out

    def _validate(
        self, source: str, rows: np.ndarray, trial: np.ndarray, labels: np.ndarray, p: Partition, donor: str
    ) -> Verdict:
        if self.validator is None:
            return Verdict(True)
        for state, row_labels in zip(trial, labels, strict=True):
            verdict = self.validator.contacts_ok(state, row_labels)
            if not verdict.ok:
                return verdict
        for seg_index in dict.fromkeys(self.frame_segment[source][rows].tolist()):
            verdict = self.segment_settles(source, seg_index, p, donor)
            if not verdict.ok:
                return verdict
        return Verdict(True)

    def segment_settles(self, source: str, seg_index: int, p: Partition, donor: str) -> Verdict:
        key = (source, seg_index, p, donor)
        verdict = self._settle_cache.get(key)
        if verdict is None:
            seg = self.segments[source][seg_index]
            ends = np.array(sorted({seg.start, seg.end - 1}))
            dframes = self.donor_frames(source, ends, donor)
            idx = np.concatenate([self._slices[e] for e in sorted(p)])
            verdict = Verdict(True)
            for t, dt in zip(ends, dframes, strict=True):
                state = self.states[source][t].copy()
                state[idx] = self.states[donor][dt][idx]
                verdict = self.validator.settles(state, self._at_rest_in(donor, int(dt), sorted(p)))
                if not verdict.ok:
                    break
            self._settle_cache[key] = verdict
        return verdict

    def settle_keys(self) -> list[tuple[str, int, Partition, str]]:
        """Every (source, segment, partition, donor) whose settling a draw may need."""
        keys = []
        for source in self.names:
            for i, seg in enumerate(self.segments[source]):
                for p in self._resampleable(source, [seg.phases]):
                    keys += [(source, i, p, d) for d in self.donors_for(source, p, [seg.phases])]
        return keys

    def precompute_settles(self, limit: int) -> int:
        """Settle every key up front when there are at most `limit` of them (one MuJoCo settle each);
        returns how many were computed (0 when over the limit: they are then settled as drawn)."""
        keys = self.settle_keys()
        if len(keys) > limit:
            return 0
        todo = [k for k in keys if k not in self._settle_cache]
        for source, i, p, donor in todo:
            self.segment_settles(source, i, p, donor)
        return len(todo)

    def _at_rest_in(self, donor: str, t: int, objects: Sequence[str]) -> list[str]:
        """The objects that the donor's own recording shows staying put after frame t (over the settle
        check's duration): only those must stay put in the counterfactual. An object a recording shows
        falling (robosuite spawns objects above the table) is not expected to rest."""
        states = self.states[donor]
        dt = np.median(np.diff(states[:, 0])) if len(states) > 1 else 0.0
        assert self.validator is not None
        settle_time = self.validator.settle_steps * self.scene.model.opt.timestep
        ahead = min(len(states) - 1, t + (max(1, int(np.ceil(settle_time / dt))) if dt > 0 else 1))
        out = []
        for name in objects:
            qp = self.scene.object_qpos_slice(name)
            moved = np.linalg.norm(
                states[ahead, 1 + qp.start : 1 + qp.start + 3] - states[t, 1 + qp.start : 1 + qp.start + 3]
            )
            if moved <= self.validator.settle_tol:
                out.append(name)
        return out


def _donor_set(source: str, names: Sequence[str], limit: int | None) -> tuple[str, ...]:
    """The other comparable demos, or `limit` of them chosen by a stable hash of the source's name (the
    same set in every process, whatever the draw's seed), in the comparable order."""
    others = [n for n in names if n != source]
    if limit is None or limit >= len(others):
        return tuple(others)
    rng = np.random.default_rng([zlib.crc32(source.encode()), len(names), limit])
    picked = set(rng.choice(len(others), size=limit, replace=False).tolist())
    return tuple(n for i, n in enumerate(others) if i in picked)


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """(start, end) of the longest run of True in a boolean array ((0, 0) when there is none)."""
    best, start = (0, 0), None
    for t, on in enumerate([*mask.tolist(), False]):
        if on and start is None:
            start = t
        elif not on and start is not None:
            if t - start > best[1] - best[0]:
                best = (start, t)
            start = None
    return best


def _all_ahead(mask: np.ndarray, steps: int) -> np.ndarray:
    """Whether `mask` holds at each row and the `steps` rows after it (rows past the end count as
    holding: nothing follows an episode's last step), along axis 0."""
    out = mask.copy()
    for k in range(1, steps + 1):
        out[:-k] &= mask[k:]
    return out


def _run_ends(mask: np.ndarray) -> np.ndarray:
    """(T,) for each index, the last index of the run of True it lies in (itself where it is False)."""
    T = len(mask)
    out = np.arange(T, dtype=np.int64)
    for t in range(T - 2, -1, -1):
        if mask[t] and mask[t + 1]:
            out[t] = out[t + 1]
    return out


def _frame_index(segments: list[Segment]) -> np.ndarray:
    out = np.empty(segments[-1].end, dtype=np.int64)
    for i, s in enumerate(segments):
        out[s.start : s.end] = i
    return out
