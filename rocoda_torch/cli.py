"""The `rocoda` command: `rocoda inspect FILE [--json]`, `rocoda demo [...]`, `rocoda augment SRC --out DST
[...]`, `rocoda --version`.

User errors (a malformed dataset) print one line, `rocoda: error: <message>`, and exit with status 2.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

from . import __version__

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # the shell's convention for SIGINT


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rocoda", description="RoCoDA robot-demonstration augmentation.")
    parser.add_argument("--version", action="version", version=f"rocoda {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    inspect = commands.add_parser("inspect", help="validate a robomimic/MimicGen HDF5 file and summarise it")
    inspect.add_argument("file", metavar="FILE")
    inspect.add_argument("--json", action="store_true", help="print the summary as JSON")
    inspect.set_defaults(handler=_inspect)

    demo = commands.add_parser("demo", help="generate source demos in simulation and augment them")
    demo.add_argument("--task", default="stack_three")
    demo.add_argument("--out", default="./rocoda_demo_out", metavar="DIR")
    demo.add_argument("--num-demos", type=_positive_int, default=10, metavar="N")
    demo.add_argument(
        "--num-generated",
        type=_positive_int,
        default=200,
        metavar="N",
        help="demos SE3Retarget generates (default 200)",
    )
    demo.add_argument(
        "--workers", type=_non_negative_int, default=2, metavar="N", help="processes for augmentation"
    )
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(handler=_demo)

    augment = commands.add_parser(
        "augment", help="run SE3Retarget / CausalResample on a dataset and write a robomimic file"
    )
    augment.add_argument("source", metavar="SRC")
    augment.add_argument("--out", required=True, metavar="DST")
    augment.add_argument(
        "--se3", type=_non_negative_int, default=0, metavar="N", help="SE3Retarget to N demos"
    )
    augment.add_argument(
        "--causal", type=_non_negative_int, default=0, metavar="K", help="K counterfactuals per demo"
    )
    augment.add_argument("--render", default="", metavar="CAM,...", help="render these cameras into the file")
    augment.add_argument("--size", type=_positive_int, default=84, metavar="S", help="rendered image size")
    augment.add_argument("--workers", type=_non_negative_int, default=0, metavar="W")
    augment.add_argument("--seed", type=int, default=0)
    augment.add_argument(
        "--asset-root",
        action="append",
        default=[],
        metavar="DIR",
        help="a folder the source's model files may read assets from (repeatable)",
    )
    augment.add_argument(
        "--no-reflections",
        action="store_true",
        help="render without mirror reflections (robosuite's floor): ~2.4x faster frames, a fifth of a "
        "grey level from the full render",
    )
    augment.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="run the stages on Ray: a cluster's address (e.g. auto), or none to start a local instance",
    )
    augment.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    augment.add_argument("--quiet", action="store_true")
    augment.set_defaults(handler=_augment)

    train = commands.add_parser("train", help="train a policy on augmented data (resumes a killed run)")
    train.add_argument("config", metavar="CONFIG", help="a JSON or TOML training config")
    train.add_argument("--out", required=True, metavar="DIR", help="the run folder (checkpoints, logs)")
    train.add_argument("--device", default=None, help="torch device (default: the config's, else cpu)")
    train.add_argument("--quiet", action="store_true")
    train.set_defaults(handler=_train)

    evaluate = commands.add_parser("eval", help="closed-loop rollouts of a trained policy checkpoint")
    evaluate.add_argument("checkpoint", metavar="CKPT")
    evaluate.add_argument("--rollouts", type=_positive_int, default=50, metavar="N")
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument("--variant", default="in_distribution", choices=VARIANT_CHOICES)
    evaluate.add_argument(
        "--horizon",
        type=_positive_int,
        default=None,
        metavar="T",
        help="steps per rollout (default: the task's)",
    )
    evaluate.add_argument("--batch", type=_positive_int, default=10, metavar="B", help="rollouts in lockstep")
    evaluate.add_argument(
        "--ensemble-k",
        type=float,
        default=None,
        metavar="K",
        help="temporal ensembling's weights exp(-K i), i = 0 for the oldest prediction (default: ACT's 0.01)",
    )
    evaluate.add_argument(
        "--no-ensemble",
        action="store_true",
        help="execute each predicted chunk open loop instead of ensembling a new chunk every step",
    )
    evaluate.add_argument(
        "--query-every",
        type=_positive_int,
        default=None,
        metavar="N",
        help="with --no-ensemble: a new chunk every N steps (default: the chunk's length)",
    )
    evaluate.add_argument("--out", default=None, metavar="DIR", help="where results go (default: the run)")
    evaluate.add_argument("--device", default="cpu")
    evaluate.add_argument("--quiet", action="store_true")
    evaluate.set_defaults(handler=_eval)
    return parser


RAY_MISSING_LINE = "--ray needs Ray: pip install 'rocoda-torch[distributed]' (or pip install ray)"
VARIANT_CHOICES = ("in_distribution", "ood_texture", "ood_distractors", "missed_grasp")  # eval.rollout's


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version and usage errors: return their status instead of exiting
        return int(exc.code or 0) if not isinstance(exc.code, str) else EXIT_USAGE
    from .errors import UsageError
    from .eval.errors import CheckpointError, ConfigError
    from .io import DatasetError
    from .sim.model_env import RecordedSceneError
    from .sim.model_file import ModelFileError
    from .sim.robosuite_names import NamingError

    try:
        return args.handler(args)
    except (
        DatasetError,
        ModelFileError,
        RecordedSceneError,
        NamingError,
        FileExistsError,
        ConfigError,
        CheckpointError,
        UsageError,
    ) as exc:
        print(f"rocoda: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("rocoda: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away (`rocoda inspect FILE | head`): end quietly, as command-line tools do.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        print(f"rocoda: error: {exc.strerror if isinstance(exc.strerror, str) else exc}", file=sys.stderr)
        return 1


def _inspect(args: argparse.Namespace) -> int:
    from .io import summarize

    summary = summarize(args.file)
    summary["scene"] = _scene_summary(args.file)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def _scene_summary(path: str) -> dict[str, Any]:
    """What the simulator boundary makes of the file: the built-in task, the recorded model's arms,
    gripper, objects, cameras, signals and success, or why there is no simulator for it."""
    from .io import read_robomimic
    from .sim.boundary import make_env
    from .sim.model_env import ModelFileEnv, RecordedSceneError
    from .sim.model_file import ModelFileError, asset_roots
    from .sim.robosuite_names import NamingError

    episodes = read_robomimic(path)
    try:
        env = make_env(episodes)
    except (ModelFileError, RecordedSceneError, NamingError) as exc:
        return {"simulator": "none", "reason": str(exc)}
    if not isinstance(env, ModelFileEnv):
        return {"simulator": f"built-in task {episodes.meta.task or env.__class__.__name__}"}
    return {
        "simulator": "recorded model_file",
        "assets": f"found under {', '.join(map(str, asset_roots())) or 'no root'}",
        **env.describe(),
    }


def _demo(args: argparse.Namespace) -> int:
    from .demo import run_demo  # imported here so `inspect` works without the simulator stack
    from .sim.tasks import TASKS

    if args.task not in TASKS:
        return _user_error(f"unknown task {args.task!r}; built-in tasks are {', '.join(sorted(TASKS))}")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        return _user_error(f"--out {args.out} is a file; the demo writes a folder of outputs")
    run_demo(
        task=args.task,
        out=args.out,
        num_demos=args.num_demos,
        seed=args.seed,
        quiet=args.quiet,
        num_generated=args.num_generated,
        num_workers=args.workers,
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    from .eval.config import load_config
    from .eval.train import train

    summary = train(load_config(args.config), args.out, progress=not args.quiet, device=args.device)
    print(json.dumps(summary, indent=2))
    print(f"RESULT train_steps_per_s={summary['train_steps_per_s']:.3f}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from .errors import UsageError
    from .eval.ensemble import ACT_ENSEMBLE_K
    from .eval.evaluate import evaluate

    if args.no_ensemble and args.ensemble_k is not None:
        raise UsageError("--ensemble-k weights the ensembled predictions: it does not go with --no-ensemble")
    if args.query_every is not None and not args.no_ensemble:
        raise UsageError(
            "--query-every sets how often a chunk is predicted when chunks run open loop: add --no-ensemble "
            "(with ensembling a chunk is predicted every step)"
        )
    summary = evaluate(
        args.checkpoint,
        rollouts=args.rollouts,
        seed=args.seed,
        variant=args.variant,
        out_dir=args.out,
        batch=args.batch,
        horizon=args.horizon,
        device=args.device,
        progress=not args.quiet,
        temporal_ensemble=not args.no_ensemble,
        ensemble_k=ACT_ENSEMBLE_K if args.ensemble_k is None else args.ensemble_k,
        query_every=args.query_every,
    )
    print(json.dumps(summary, indent=2))
    print(f"RESULT success_rate={summary['success_rate']:.4f}")
    return 0


def _user_error(message: str) -> int:
    print(f"rocoda: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def _augment(args: argparse.Namespace) -> int:
    from .augment import augment
    from .sim.boundary import SimOptions

    cameras = [c for c in args.render.split(",") if c]
    backend = None
    if args.ray is not None:
        from .backends import RayBackend, ray_available

        if not ray_available():
            return _user_error(RAY_MISSING_LINE)
        backend = RayBackend(address=None if args.ray == "local" else args.ray)
    summary = augment(
        args.source,
        args.out,
        se3=args.se3,
        causal=args.causal,
        render=cameras,
        size=args.size,
        workers=args.workers,
        backend=backend,
        seed=args.seed,
        sim=SimOptions(asset_roots=tuple(args.asset_root), reflections=not args.no_reflections),
        progress=not args.quiet,
        overwrite=args.overwrite,
    )
    print(json.dumps(summary, indent=2))
    return 0


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as aligned text: a header of facts, then a table of keys."""
    lengths = summary["lengths"]
    space = summary["action_space"]
    filters = ", ".join(f"{k} ({n})" for k, n in summary["filter_keys"].items()) or "none"
    datagen = summary["datagen_info"]
    facts = [
        ("file", summary["file"]),
        ("env", summary["env_name"] or "unknown"),
        ("task", summary["task"] or "-"),
        ("demos", f"{summary['n_demos']} ({summary['total_samples']} samples)"),
        ("length", f"min {lengths['min']}  mean {lengths['mean']:.1f}  max {lengths['max']}"),
        ("arms", ", ".join(summary["arms"])),
        ("action space", f"{space['kind']}, {space['dims_per_arm']} per arm, {space['dim']} total"),
        ("cameras", ", ".join(summary["cameras"]) or "none"),
        ("entities", ", ".join(e["name"] for e in summary["entities"]) or "none"),
        ("metadata", summary["meta_source"]),
        ("filter keys", filters),
        (
            "datagen_info",
            f"{'yes' if datagen['present'] else 'no'} ({datagen['demos']}/{summary['n_demos']} demos)",
        ),
    ]
    facts += _scene_facts(summary.get("scene"))
    width = max(len(name) for name, _ in facts)
    lines = [f"{name:<{width}}  {value}" for name, value in facts]
    lines += ["", *_key_lines(summary["keys"])]
    differences = summary["key_differences"]
    if differences["count"]:
        lines.append(f"\nnote: {differences['count']} demo(s) have different keys from the first, e.g.:")
        for note in differences["demos"]:
            lines.append(f"  {note['demo']}: missing {note['missing'] or '-'}, extra {note['extra'] or '-'}")
    return "\n".join(lines)


def _scene_facts(scene: dict[str, Any] | None) -> list[tuple[str, str]]:
    if not scene:
        return []
    facts = [("simulator", scene["simulator"])]
    if "reason" in scene:
        facts.append(("why", scene["reason"]))
    if "assets" in scene:
        facts.append(("assets", scene["assets"]))
    for arm, a in scene.get("arms", {}).items():
        facts.append((f"arm {arm}", f"{len(a['joints'])} joints ({a['drive']}), tool site {a['tool_site']}"))
        facts.append(
            (f"gripper {arm}", f"{len(a['fingers'])} finger joints, actuators {a['gripper_actuators']}")
        )
    if "objects" in scene:
        facts.append(("objects", ", ".join(f"{k} ({v})" for k, v in scene["objects"].items()) or "none"))
        facts.append(("scene cameras", ", ".join(scene["cameras"])))
        facts.append(("signals", "; ".join(f"{k}: {v}" for k, v in scene["signals"].items()) or "none"))
        facts.append(("success", "; ".join(scene["success"]) or "unknown"))
        facts.append(("not recomputable", ", ".join(scene["not_recomputable_obs"]) or "none"))
    return facts


def _key_lines(keys: dict[str, dict[str, Any]]) -> list[str]:
    rows = [
        (rel, "(" + ", ".join(map(str, k["shape"])) + ("," if len(k["shape"]) == 1 else "") + ")", k["dtype"])
        for rel, k in keys.items()
    ]
    header = ("key (first demo)", "per-step shape", "dtype")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(2)]
    return [f"{a:<{widths[0]}}  {b:<{widths[1]}}  {c}" for a, b, c in [header, *rows]]
