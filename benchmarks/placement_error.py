"""Where a policy lets each piece go and where it comes to rest, against its seat (three-piece assembly's
two pieces in their sockets, coffee's pod in the machine's holder, stack_three's green cube on the red
and blue on green), beside where the demos it was trained on let go: the measurement behind "no row seats
piece 1" and "the pod is carried to the holder but not inserted", which task success and the subtask
rates cannot give.

    python benchmarks/placement_error.py CKPT [CKPT ...] [--rollouts 20] [--seed 1000] [--demos 200]
        [--page PAGE] [--execution HOW ...]

Each checkpoint (a policy trained on `three_piece_assembly`, `coffee` or `stack_three`, e.g. a
`paper_tables.py` run's last `checkpoints/step_*.pt`; all of one task) is rolled out as `rocoda eval`
does, on the same initial scenes for the same `--seed` (`paper_tables.py` evaluates training seed S with
seed 1000 + S, so its first rollouts are these). At every step the script reads each piece's pose in its
support's frame (piece 1 in the base, piece 2 in piece 1, the pod in the machine, each cube in the one
below), relative to where the seated piece sits: the x/y error (the larger of the two), the height above
the seat, the heading error (modulo the half turn a rectangle allows; none for the round pod and the
cubes) and the tilt (the angle between the piece's and the support's up axes). For each rollout it records:

- carried: the piece, grasped, came within 2 cm (each of x and y) of its seat;
- let go: the state after the first opening command that follows a step with the piece grasped, at the
  release nearest the seat within 2 cm. The same is read from the checkpoint's own training data (rebuilt
  from its config: the cache serves it), in the first `--demos` episodes, from the recorded states;
- set down: after a grasp, the piece, free of the arm and at rest (slower than 5 cm/s), lay within 2 cm of
  its seat; the errors of its closest such rest. Three-piece assembly's seat check (`insert_1`,
  `insert_2`) asks for 4 mm, 4 mm and 0.1 rad; the pod fits its holder's cup within 4 mm of its centre and
  sits on the floor within 6 mm; a cube sits on the one below within its half size (21 mm) and 8 mm of
  one cube height. A piece tilted past about 10 degrees is wider across than its socket.

Rows are named by the run folder (`<row>/seed<S>-<digest>`), and by how the actions were executed where
`--execution` is given otherwise than ACT's ensembling (`ensemble:K`, `every:N`, `chunk`: each checkpoint is
rolled out under each, on the same scenes). Nothing in the run folders is written. The
tables go to docs/benchmarks/placement_error.md (three-piece assembly) or placement_error_<task>.md, and
the picture of the releases to docs/images/ under the same name; `--page` names another, so that one set
of checkpoints does not replace another's.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the caller chose a backend

import argparse
import math
from dataclasses import asdict, dataclass, field

import numpy as np
from _plot import scatter_panels
from _report import report, table
from _runs import (
    EXECUTION_HELP,
    EXECUTION_NOTE,
    checkpoint_arguments,
    gripper_column,
    median,
    parse_execution,
    per_checkpoint,
    run_label,
    shown,
    slope,
    training_episodes,
)

from rocoda_torch.eval.evaluate import checkpoint_rollouts
from rocoda_torch.eval.train import load_checkpoint
from rocoda_torch.sim.tasks import coffee, stack_three
from rocoda_torch.sim.tasks.three_piece_assembly import (
    BASE_SOCKET_INNER,
    BLOCK_HALF,
    PEG_HALF,
    SEAT_TOL_XY,
    SEAT_TOL_YAW,
    SEAT_TOL_Z,
    SEATED_1,
    SEATED_2,
    SOCKET1_INNER,
)
from rocoda_torch.sim.tasks.vocabulary import (
    ARM,
    REST_SPEED,
    in_frame,
    released,
    resting,
    yaw_of,
)

NEAR = 0.02  # m, each of x and y: "at the socket"


def jam_tilt(half_width: float, half_height: float, inner: float) -> float:
    """The tilt (rad) above which a piece (a box's narrower half width, or a cylinder's radius, and its
    half height) is wider across its tilt than a socket of half width `inner`: tilted more, it cannot go
    down into the socket until it straightens (its width across is 2 (w cos t + h sin t))."""
    reach = math.hypot(half_width, half_height)
    return math.atan2(half_height, half_width) - math.acos(inner / reach)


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
    jams: dict[str, float]  # piece -> the tilt above which it is wider across than its socket (if any)

    def fits(self, heading: float) -> bool:
        return self.tol_heading is None or heading < self.tol_heading

    def seated(self, error: tuple[float, float, float, float]) -> bool:
        """x/y, height and heading within the seat check."""
        xy, dz, heading, _ = error
        return xy < self.tol_xy and abs(dz) < self.tol_z and self.fits(heading)


CUBE_ON_CUBE = np.array([0.0, 0.0, 2 * stack_three.HALF])
POD_SEATED = np.array([coffee.HOLDER_X, 0.0, coffee.HOLDER_FLOOR + coffee.POD_HALF])
SEATS = {
    "three_piece_assembly": Seats(
        (("piece_1", "base", SEATED_1, "grasp_1"), ("piece_2", "piece_1", SEATED_2, "grasp_2")),
        SEAT_TOL_XY,
        SEAT_TOL_Z,
        SEAT_TOL_YAW,
        "socket",
        "Three-piece assembly",
        {
            "piece_1": jam_tilt(min(BLOCK_HALF[:2]), BLOCK_HALF[2], min(BASE_SOCKET_INNER)),
            "piece_2": jam_tilt(min(PEG_HALF[:2]), PEG_HALF[2], min(SOCKET1_INNER)),
        },
    ),
    # The cup is 4 mm wider than the pod on each side: off by more, the pod lands on the rim.
    "coffee": Seats(
        (("coffee_pod", coffee.MACHINE, POD_SEATED, "grasp"),),
        coffee.HOLDER_INNER - coffee.POD_RADIUS,
        0.006,
        None,
        "holder",
        "Coffee",
        {"coffee_pod": jam_tilt(coffee.POD_RADIUS, coffee.POD_HALF, coffee.HOLDER_INNER)},
    ),
    # A cube on a cube has no socket: `on_top` asks for its centre within one half size of the lower
    # cube's (radially; the x/y error here is the larger of the two), one cube height up within 8 mm,
    # and any heading.
    "stack_three": Seats(
        (
            ("cube_green", "cube_red", CUBE_ON_CUBE, "grasp_green"),
            ("cube_blue", "cube_green", CUBE_ON_CUBE, "grasp_blue"),
        ),
        stack_three.HALF,
        0.008,
        None,
        "lower cube",
        "Stack three",
        {},
    ),
}


def seat_error(scene, piece: str, support: str, where: np.ndarray) -> tuple[float, float, float, float]:
    """(x/y error, height above the seat, heading error, tilt) of a piece against its seat: x/y the larger
    of the two in the support's frame; heading modulo the half turn a rectangle allows; tilt the angle
    between the piece's and the support's up axes (a piece a few mm narrower than its socket jams in it
    when it comes down tilted)."""
    offset = in_frame(scene, piece, support) - where
    Ts, Tp = scene.object_pose_matrix(support), scene.object_pose_matrix(piece)
    rel = yaw_of(Ts[:3, :3].T @ Tp[:3, :3])
    heading = abs((rel + math.pi / 2) % math.pi - math.pi / 2)
    tilt = math.acos(float(np.clip(Ts[:3, 2] @ Tp[:3, 2], -1.0, 1.0)))
    return float(np.abs(offset[:2]).max()), float(offset[2]), heading, tilt


def nearer(best, new):
    """Of two seat errors (or None), the one nearer the seat in x/y."""
    return new if best is None or new[0] < best[0] else best


Pair = tuple[
    str, str, np.ndarray, str
]  # (piece, support, seated centre in the support's frame, grasp signal)


@dataclass
class PieceWatch:
    """One episode (a rollout, or a recorded demo read state by state), one piece: what it came to, where it
    left the hand near the seat, and its closest rest there (seat errors as `seat_error` gives them)."""

    grasped: bool = False
    carried: bool = False
    set_down: bool = False
    best: tuple[float, float, float, float] | None = None  # the free, resting piece nearest the seat
    let_go: tuple[float, float, float, float] | None = None  # the release nearest the seat
    let_go_opened: bool = False  # that release followed an opening command (not a slip)
    let_go_offset: tuple[float, float] | None = None  # that release's x, y from the seat (support frame)
    let_go_world: tuple[float, float] | None = None  # the piece's world x, y there
    seat_world: tuple[float, float] | None = None  # the seat's world x, y there
    first_let_go: tuple[float, float, float, float] | None = None  # the first release, wherever it was
    first_let_go_opened: bool = False
    lowest_carried: float | None = None  # the lowest height above the seat, held within 2 cm of it
    holding: bool = False  # grasped, and the arm has touched it ever since

    def see(self, scene, signals: dict, opening: bool, pair: Pair) -> None:
        """One state: `opening` says whether the command that led to it opened the gripper."""
        piece, support, where, grasp = pair
        error = seat_error(scene, piece, support, where)
        near = error[0] < NEAR
        free = released(scene, ARM, piece)
        if signals[grasp]:
            self.grasped = self.holding = True
            self.carried |= near
            if near and (self.lowest_carried is None or error[1] < self.lowest_carried):
                self.lowest_carried = error[1]
        elif self.holding and free:  # the first state it is out of the hand since the grasp
            self.holding = False
            if self.first_let_go is None:
                self.first_let_go, self.first_let_go_opened = error, opening
            if near and nearer(self.let_go, error) is error:
                self.let_go, self.let_go_opened = error, opening
                dx, dy = (in_frame(scene, piece, support) - where)[:2]
                self.let_go_offset = (float(dx), float(dy))
                T = scene.object_pose_matrix(support)
                self.let_go_world = tuple(float(v) for v in scene.object_pose_matrix(piece)[:2, 3])
                self.seat_world = tuple(float(v) for v in (T[:3, :3] @ where + T[:3, 3])[:2])
        if self.grasped and not self.holding and near and free and resting(scene, piece):
            self.set_down = True
            self.best = nearer(self.best, error)


@dataclass
class CheckpointWatch:
    seats: Seats
    pieces: dict[int, dict[str, PieceWatch]] = field(default_factory=dict)

    def __call__(self, rollout: int, t: int, env) -> None:
        signals = env.signals()
        opening = env.controllers[ARM].gripper_goal <= 0
        watches = self.pieces.setdefault(rollout, {p[0]: PieceWatch() for p in self.seats.pairs})
        for pair in self.seats.pairs:
            watches[pair[0]].see(env.scene, signals, opening, pair)


def demo_watches(ckpt: dict, count: int, seats: Seats) -> list[dict[str, dict]]:
    """The first `count` training episodes of the checkpoint's data, watched as the rollouts are, from their
    recorded states (the state after each action, with that action's gripper command): episode -> piece ->
    PieceWatch's fields."""
    env, episodes = training_episodes(ckpt, count)
    col = gripper_column(env, ARM)
    out = []
    for e in episodes:
        watches = {p[0]: PieceWatch() for p in seats.pairs}
        for t in range(len(e) - 1):
            env.set_state(e.states[t + 1])
            signals = env.signals()
            for pair in seats.pairs:
                watches[pair[0]].see(env.scene, signals, bool(e.actions[t, col] <= 0), pair)
        out.append({p: asdict(w) for p, w in watches.items()})
    env.scene.close()
    return out


def watch_checkpoint(
    path: str, rollouts: int, seed: int, horizon: int | None, demos: int, execution: str = "ensemble"
) -> tuple[str, int, dict, list]:
    """(task, rollouts run, rollout -> piece -> PieceWatch's fields, the same for the demos) of one
    checkpoint, its actions executed as `execution` (an --execution value) says (plain values, so that a
    worker process can hand them back)."""
    ckpt = load_checkpoint(path)
    task = ckpt["data"]["task"]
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
        **parse_execution(execution),
    )
    pieces = {i: {p: asdict(w) for p, w in ws.items()} for i, ws in watch.pieces.items()}
    demo_pieces = demo_watches(ckpt, demos, SEATS[task]) if demos else []
    return task, len(outcome.success), pieces, demo_pieces


def rest_row(name: str, piece: str, ws: list[PieceWatch], seats: Seats) -> list[str]:
    best = [w.best for w in ws if w.best is not None]
    xy, dz, heading, tilt = ([b[k] for b in best] for k in range(4))
    return [
        name,
        piece,
        f"{sum(w.grasped for w in ws)} / {len(ws)}",
        f"{sum(w.carried for w in ws)}",
        f"{len(best)}",
        median(xy, 1000),
        median(dz, 1000),
        median([math.degrees(h) for h in heading], 1) if seats.tol_heading else "-",
        median([math.degrees(a) for a in tilt], 1),
        f"{sum(e < seats.tol_xy for e in xy)}",
        f"{sum(seats.fits(h) for h in heading)}" if seats.tol_heading else "-",
        f"{sum(seats.seated(b) for b in best)}",
    ]


def let_go_row(name: str, piece: str, ws: list[PieceWatch], seats: Seats) -> list[str]:
    let = [w for w in ws if w.let_go is not None]
    xy, dz, _, tilt = ([w.let_go[k] for w in let] for k in range(4))
    return [
        name,
        piece,
        f"{len(let)} / {len(ws)}",
        f"{sum(w.let_go_opened for w in let)}",
        median(xy, 1000),
        median(dz, 1000),
        median([math.degrees(a) for a in tilt], 1),
        f"{sum(e < seats.tol_xy for e in xy)}",
        f"{sum(a < seats.jams[piece] for a in tilt)}" if piece in seats.jams else "-",
        " / ".join(slope([w.seat_world[k] for w in let], [w.let_go_world[k] for w in let]) for k in (0, 1)),
    ]


def first_let_go_row(name: str, piece: str, ws: list[PieceWatch]) -> list[str]:
    let = [w for w in ws if w.first_let_go is not None]
    xy, dz = ([w.first_let_go[k] for w in let] for k in range(2))
    lows = [w.lowest_carried for w in ws if w.lowest_carried is not None]
    return [
        name,
        piece,
        f"{len(lows)}",
        median(lows, 1000),
        f"{len(let)} / {sum(w.grasped for w in ws)}",
        f"{sum(w.first_let_go_opened for w in let)}",
        f"{sum(e < NEAR for e in xy)}",
        median(xy, 1000),
        median(dz, 1000),
    ]


def let_go_picture(page: str, seats: Seats, labels: list[str], watched: list) -> None:
    """docs/images/<page>.png: where each piece left the hand near its seat, x/y in the support's frame,
    a panel a (checkpoint, execution) and piece: the demos grey, the rollouts' opened releases green, slips
    red."""
    panels = []
    for name, (_, n, pieces, demo_pieces) in zip(labels, watched, strict=True):
        for piece, *_ in seats.pairs:
            points = [
                (d[piece]["let_go_offset"][0] * 1000, d[piece]["let_go_offset"][1] * 1000, None)
                for d in demo_pieces
                if d[piece]["let_go_offset"] is not None
            ]
            for i in range(n):
                w = pieces.get(i, {}).get(piece)
                if w and w["let_go_offset"] is not None:
                    x, y = w["let_go_offset"]
                    points.append((x * 1000, y * 1000, 2 if w["let_go_opened"] else 3))
            run, _, how = name.partition(" [")
            label = run.split("-")[0] + (f" [{how}" if how else "")
            panels.append((label if len(seats.pairs) == 1 else f"{label}, {piece}", points))
    boxed = seats.tol_xy < NEAR  # a seat as wide as the panel (a cube's) is not drawn
    scatter_panels(
        page,
        f"{seats.title}: where the piece leaves the hand, against its {seats.what}",
        panels,
        span=NEAR * 1000,
        axes=(f"x from the seat in the {seats.what}'s frame (mm)", "y (mm)"),
        note="grey: training demos; green: rollouts, let go by an opening command; red: slipped out of a "
        "closed hand" + (f"; square: the seat's {seats.tol_xy * 1000:.0f} mm" if boxed else ""),
        square=seats.tol_xy * 1000 if boxed else None,
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoints", nargs="+", help="checkpoints of one task (see above)")
    checkpoint_arguments(parser)
    parser.add_argument("--demos", type=int, default=200, help="training episodes read per checkpoint")
    parser.add_argument("--quick", action="store_true", help="3 rollouts of 100 steps, 10 demos")
    parser.add_argument(
        "--page",
        help="the report's name (docs/benchmarks/PAGE.md, docs/images/PAGE.png); by default "
        "placement_error for three-piece assembly, placement_error_<task> otherwise",
    )
    parser.add_argument("--execution", action="append", metavar="HOW", help=EXECUTION_HELP)
    args = parser.parse_args()
    executions = args.execution or ["ensemble"]
    for how in executions:
        parse_execution(how)  # a bad value ends the run before any rollout
    rollouts, horizon, demos = (3, 100, 10) if args.quick else (args.rollouts, None, args.demos)
    # One row a (checkpoint, execution): the checkpoint's label, and the execution where it is not ACT's.
    runs = [(path, how) for path in args.checkpoints for how in executions]
    labels = [run_label(path) + ("" if how == "ensemble" else f" [{how}]") for path, how in runs]
    # A checkpoint's demos are read once, with its first execution, and shared by its other rows.
    jobs = [
        (path, rollouts, args.seed, horizon, demos if how == executions[0] else 0, how) for path, how in runs
    ]
    watched = per_checkpoint(watch_checkpoint, jobs, args.workers)
    first = {path: w for (path, how), w in zip(runs, watched, strict=True) if how == executions[0]}
    watched = [(*w[:3], first[path][3]) for (path, _), w in zip(runs, watched, strict=True)]
    tasks = sorted({task for task, *_ in watched})
    if len(tasks) > 1:
        raise SystemExit(f"the checkpoints are policies for several tasks {tasks}: give those of one")
    seats = SEATS[tasks[0]]
    rows, let_go_rows, first_rows, results = [], [], [], {}
    for (_, how), name, (_, n, pieces, demo_pieces) in zip(runs, labels, watched, strict=True):
        for piece, *_ in seats.pairs:
            ws = [PieceWatch(**pieces[i][piece]) if i in pieces else PieceWatch() for i in range(n)]
            ds = [PieceWatch(**d[piece]) for d in demo_pieces]
            groups = [(f"{name}: rollouts", ws)]
            if how == executions[0]:
                groups.insert(0, (f"{name.split(' [')[0]}: training demos", ds))
            for label, group in groups:
                rows.append(rest_row(label, piece, group, seats))
                let_go_rows.append(let_go_row(label, piece, group, seats))
                first_rows.append(first_let_go_row(label, piece, group))
            # <row>_seed<S>[_<execution>]_<piece>
            tag = name.partition(" [")[2].rstrip("]").replace(":", "")
            key = f"{name.split('-')[0].replace('/', '_')}{f'_{tag}' if tag else ''}_{piece}"
            best = [w.best for w in ws if w.best is not None]
            results[f"set_down_rate_{key}"] = len(best) / n if n else math.nan
            results[f"seated_pose_rate_{key}"] = sum(map(seats.seated, best)) / n if n else math.nan
    header = [
        "run",
        "piece",
        "grasped",
        f"carried to the {seats.what}",
        "set down near it",
        "median x/y error (mm)",
        "median height above seat (mm)",
        "median heading error (deg)",
        "median tilt (deg)",
        f"x/y within {seats.tol_xy * 1000:.0f} mm",
        f"heading within {seats.tol_heading} rad" if seats.tol_heading else "heading (any fits)",
        "all three within the seat check",
    ]
    let_go_header = [
        "run",
        "piece",
        f"let go within {NEAR * 100:.0f} cm",
        "by an opening command",
        "median x/y error (mm)",
        "median height above seat (mm)",
        "median tilt (deg)",
        f"x/y within {seats.tol_xy * 1000:.0f} mm",
        "tilted less than jams",
        "release follows the seat: x / y",
    ]
    first_header = [
        "run",
        "piece",
        "carried near the seat",
        "median lowest height held there (mm above seat)",
        "released after a grasp",
        "by an opening command",
        f"within {NEAR * 100:.0f} cm",
        "median x/y error (mm)",
        "median height above seat (mm)",
    ]
    body = (
        f"{rollouts} rollouts a checkpoint, seed {args.seed}"
        f"{f', {horizon} steps' if horizon else ''}; the first {demos} training episodes of each "
        "checkpoint's data beside its rollouts (recorded states: nothing is stepped). The checkpoints "
        f"(with `--rollouts {rollouts} --seed {args.seed} --demos {demos}"
        + "".join(f" --execution {how}" for how in executions if args.execution)
        + "`):\n\n"
        + "".join(f"- `{shown(p)}`\n" for p in args.checkpoints)
        + ("" if executions == ["ensemble"] else EXECUTION_NOTE)
        + f"\n## Where each piece comes to rest\n\nErrors are those of each episode's closest rest (free "
        f"of the arm, slower than {REST_SPEED * 100:.0f} cm/s) within {NEAR * 100:.0f} cm of the seat; "
        "the last three columns count episodes.\n\n"
        + table(header, rows)
        + "\n\n## Where each piece is let go\n\nThe first state a grasped piece is out of the hand (no "
        f"contact with the arm), at the release nearest the seat within {NEAR * 100:.0f} cm (one an "
        'episode). "By an opening command": the command that led to that state opened the gripper (the '
        "others slipped out of a closed hand). Tilt: the angle between the piece's and its support's up "
        "axes"
        + (
            "; tilted more than "
            + ", ".join(f"{math.degrees(a):.1f} deg ({p})" for p, a in seats.jams.items())
            + ", a piece is wider across than its socket and cannot go down into it until it straightens. "
            if seats.jams
            else " (no socket here to jam in). "
        )
        + "The two columns before the last count releases. The last: the least-squares slope of the "
        "piece's world x (y) at the release on the seat's world x (y) there, over the episodes; 1 when "
        "the hand goes wherever the seat is, below 1 when it lets go nearer where the seat is on "
        "average.\n\n"
        + table(let_go_header, let_go_rows)
        + "\n\n## How low each piece is held, and where it first leaves the hand\n\nThe episodes that "
        f"carried the piece within {NEAR * 100:.0f} cm of its seat (each of x and y) and the median of the "
        "lowest height above the seat it was held at there (how far down the hand brought it). Then the "
        "first state out of the hand after the first grasp, wherever it is (a piece let go far from its "
        "seat never enters the table above): how many of the episodes that grasped it let it go, how "
        f"many by an opening command, how many within {NEAR * 100:.0f} cm of the seat, and the seat "
        "errors there.\n\n" + table(first_header, first_rows)
    )
    task = tasks[0]
    page = args.page or ("placement_error" if task == "three_piece_assembly" else f"placement_error_{task}")
    if not args.quick:  # a quick run must not replace the picture the docs show
        let_go_picture(page, seats, labels, watched)
    report(
        "placement_error",
        f"{seats.title}: where each piece is let go and comes to rest against its {seats.what}",
        body,
        results,
        args.quick,
        page=page,
    )


if __name__ == "__main__":
    main()
