"""How far from its seat a policy sets each piece down (three-piece assembly's two pieces in their sockets,
coffee's pod in the machine's holder): the measurement behind "no row seats piece 1", which task success
and the subtask rates cannot give.

    python benchmarks/placement_error.py CKPT [CKPT ...] [--rollouts 20] [--seed 1000]

Each checkpoint (a policy trained on `three_piece_assembly` or `coffee`, e.g. a `paper_tables.py` run's
last `checkpoints/step_*.pt`; all of one task) is rolled out as `rocoda eval` does, on the same initial
scenes for the same `--seed` (`paper_tables.py` evaluates training seed S with seed 1000 + S, so its first
rollouts are these). At every step the script reads each piece's pose in its support's frame (piece 1 in
the base, piece 2 in piece 1, the pod in the machine), relative to where the seated piece sits, and
records for each rollout:

- carried: the piece, grasped, came within 2 cm (each of x and y) of its seat;
- set down: after a grasp, the piece, free of the arm, rested within 2 cm of its seat;
- of the set-down rollouts, at the step the free piece was closest to its seat: the x/y error (the larger
  of the two), the height above the seat, and the heading error (modulo the half turn a rectangle allows;
  none for the round pod). Three-piece assembly's seat check (`insert_1`, `insert_2`) asks for 4 mm, 4 mm
  and 0.1 rad; the pod fits its holder's cup within 4 mm of its centre and sits on the floor within 6 mm.

Rows are named by the run folder (`<row>/seed<S>-<digest>`). Nothing in the run folders is written. The
table goes to docs/benchmarks/placement_error.md (three-piece assembly) or placement_error_<task>.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the caller chose a backend

import argparse
import math
from dataclasses import asdict, dataclass, field

import numpy as np
from _report import report, table
from _runs import checkpoint_arguments, median, per_checkpoint, run_label, shown

from rocoda_torch.eval.evaluate import checkpoint_rollouts
from rocoda_torch.eval.train import load_checkpoint
from rocoda_torch.sim.tasks import coffee
from rocoda_torch.sim.tasks.three_piece_assembly import (
    SEAT_TOL_XY,
    SEAT_TOL_YAW,
    SEAT_TOL_Z,
    SEATED_1,
    SEATED_2,
)
from rocoda_torch.sim.tasks.vocabulary import ARM, in_frame, released, yaw_of

NEAR = 0.02  # m, each of x and y: "at the socket"


@dataclass(frozen=True)
class Seats:
    """A task's pieces and what seats them."""

    # (piece, support, where the seated piece's centre sits in the support's frame, its grasp signal)
    pairs: tuple[tuple[str, str, np.ndarray, str], ...]
    tol_xy: float
    tol_z: float
    tol_heading: float | None  # None: a round piece, any heading fits
    what: str  # the seat, in the report's title
    title: str  # the task, in the report's title


POD_SEATED = np.array([coffee.HOLDER_X, 0.0, coffee.HOLDER_FLOOR + coffee.POD_HALF])
SEATS = {
    "three_piece_assembly": Seats(
        (("piece_1", "base", SEATED_1, "grasp_1"), ("piece_2", "piece_1", SEATED_2, "grasp_2")),
        SEAT_TOL_XY,
        SEAT_TOL_Z,
        SEAT_TOL_YAW,
        "socket",
        "Three-piece assembly",
    ),
    # The cup is 4 mm wider than the pod on each side: off by more, the pod lands on the rim.
    "coffee": Seats(
        (("coffee_pod", coffee.MACHINE, POD_SEATED, "grasp"),),
        coffee.HOLDER_INNER - coffee.POD_RADIUS,
        0.006,
        None,
        "holder",
        "Coffee",
    ),
}


@dataclass
class PieceWatch:
    """One rollout, one piece: what it came to, and its closest free rest near the seat."""

    grasped: bool = False
    carried: bool = False
    set_down: bool = False
    best: tuple[float, float, float] | None = None  # (x/y error, height above seat, heading error)


@dataclass
class CheckpointWatch:
    seats: Seats
    pieces: dict[int, dict[str, PieceWatch]] = field(default_factory=dict)

    def __call__(self, rollout: int, t: int, env) -> None:
        scene = env.scene
        signals = env.signals()
        watches = self.pieces.setdefault(rollout, {p: PieceWatch() for p, *_ in self.seats.pairs})
        for piece, support, where, grasp in self.seats.pairs:
            w = watches[piece]
            offset = in_frame(scene, piece, support) - where
            xy = float(np.abs(offset[:2]).max())
            if signals[grasp]:
                w.grasped = True
                w.carried |= xy < NEAR
            elif w.grasped and xy < NEAR and released(scene, ARM, piece):
                w.set_down = True
                if w.best is None or xy < w.best[0]:
                    Ts, Tp = scene.object_pose_matrix(support), scene.object_pose_matrix(piece)
                    rel = yaw_of(Ts[:3, :3].T @ Tp[:3, :3])
                    heading = abs((rel + math.pi / 2) % math.pi - math.pi / 2)  # a half turn fits
                    w.best = (xy, float(offset[2]), heading)


def watch_checkpoint(path: str, rollouts: int, seed: int, horizon: int | None) -> tuple[str, int, dict]:
    """(task, rollouts run, rollout -> piece -> PieceWatch's fields) of one checkpoint (plain values, so
    that a worker process can hand them back)."""
    task = load_checkpoint(path)["data"]["task"]
    if task not in SEATS:
        raise SystemExit(f"{path}: a policy for {task!r}; the tasks with seats are {sorted(SEATS)}")
    watch = CheckpointWatch(SEATS[task])
    _, outcome = checkpoint_rollouts(
        path,
        rollouts=rollouts,
        seed=seed,
        horizon=horizon,
        progress=False,
        record_frames=False,
        on_step=watch,
    )
    pieces = {i: {p: asdict(w) for p, w in ws.items()} for i, ws in watch.pieces.items()}
    return task, len(outcome.success), pieces


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoints", nargs="+", help="checkpoints of one task (see above)")
    checkpoint_arguments(parser)
    parser.add_argument("--quick", action="store_true", help="3 rollouts of 100 steps each")
    args = parser.parse_args()
    rollouts, horizon = (3, 100) if args.quick else (args.rollouts, None)
    jobs = [(path, rollouts, args.seed, horizon) for path in args.checkpoints]
    watched = per_checkpoint(watch_checkpoint, jobs, args.workers)
    tasks = sorted({task for task, _, _ in watched})
    if len(tasks) > 1:
        raise SystemExit(f"the checkpoints are policies for several tasks {tasks}: give those of one")
    seats = SEATS[tasks[0]]
    fits = lambda h: seats.tol_heading is None or h < seats.tol_heading
    rows, results = [], {}
    for path, (_, n, pieces) in zip(args.checkpoints, watched, strict=True):
        name = run_label(path)
        for piece, *_ in seats.pairs:
            ws = [PieceWatch(**pieces[i][piece]) if i in pieces else PieceWatch() for i in range(n)]
            best = [w.best for w in ws if w.best is not None]
            xy, dz, heading = ([b[k] for b in best] for k in range(3))
            within_xy = sum(e < seats.tol_xy for e in xy)
            within_yaw = sum(fits(h) for h in heading)
            within_all = sum(e < seats.tol_xy and fits(h) and abs(z) < seats.tol_z for e, z, h in best)
            rows.append(
                [
                    name,
                    piece,
                    f"{sum(w.grasped for w in ws)} / {n}",
                    f"{sum(w.carried for w in ws)}",
                    f"{len(best)}",
                    median(xy, 1000),
                    median(dz, 1000),
                    median([math.degrees(h) for h in heading], 1) if seats.tol_heading else "-",
                    f"{within_xy}",
                    f"{within_yaw}" if seats.tol_heading else "-",
                    f"{within_all}",
                ]
            )
            key = f"{name.split('/')[0]}_{piece}"
            results[f"set_down_rate_{key}"] = len(best) / n if n else math.nan
            results[f"seated_pose_rate_{key}"] = within_all / n if n else math.nan
    header = [
        "run",
        "piece",
        "grasped",
        f"carried to the {seats.what}",
        "set down near it",
        "median x/y error (mm)",
        "median height above seat (mm)",
        "median heading error (deg)",
        f"x/y within {seats.tol_xy * 1000:.0f} mm",
        f"heading within {seats.tol_heading} rad" if seats.tol_heading else "heading (any fits)",
        "all three within the seat check",
    ]
    body = (
        f"{rollouts} rollouts a checkpoint, seed {args.seed}"
        f"{f', {horizon} steps' if horizon else ''}. Errors are those of each rollout's closest free rest "
        f"within {NEAR * 100:.0f} cm of the seat; the last three columns count rollouts. The checkpoints "
        f"(with `--rollouts {rollouts} --seed {args.seed}`):\n\n"
        + "".join(f"- `{shown(p)}`\n" for p in args.checkpoints)
        + "\n"
        + table(header, rows)
    )
    task = tasks[0]
    report(
        "placement_error",
        f"{seats.title}: how far from the {seats.what} each piece is set down",
        body,
        results,
        args.quick,
        page=None if task == "three_piece_assembly" else f"placement_error_{task}",
    )


if __name__ == "__main__":
    main()
