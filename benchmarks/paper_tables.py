"""The paper's tables at CPU scale: train ACT on each row's augmented data, score it by closed-loop
rollouts, and keep one record per (table, row, seed) in a results store.

    python benchmarks/paper_tables.py --table main              # runs what the store lacks, then reports
    python benchmarks/paper_tables.py --table generalization --seeds 0
    python benchmarks/paper_tables.py --report                  # tables and plots from the store only
    python benchmarks/paper_tables.py --quick                   # one row, one seed, a few hundred steps

A rerun skips the records the store already has (for the same profile: steps, sizes, rollouts); an
interrupted run resumes its training from the last checkpoint of its run folder (`--work`); where a profile
change touched only the evaluation (a new variant), or where another table's row trained the very same
config, that finished run is evaluated again rather than trained again (the record says `train_reused_from`
and `train_reused_row`). Records are appended to `benchmarks/results/paper_tables.jsonl` as each
(row, seed) finishes; commit it as it grows.
`--device cuda` runs the same set on a GPU.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import copy
import datetime
import hashlib
import json
import math
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _plot import bar_chart, line_chart
from _report import machine, report, table

from rocoda_torch.eval.config import TrainConfig
from rocoda_torch.eval.device import resolve_device
from rocoda_torch.eval.errors import ConfigError
from rocoda_torch.eval.evaluate import evaluate
from rocoda_torch.eval.train import train
from rocoda_torch.sim.tasks import make_task
from rocoda_torch.transforms import CausalResample

ROOT = Path(__file__).resolve().parent.parent
STORE = ROOT / "benchmarks" / "results" / "paper_tables.jsonl"

# The CPU-scale profile every row uses (chosen by measurement: docs/results.md); --steps, --rollouts and
# --image-size override it and change the profile digest, so records of different profiles never mix.
PROFILE = {
    "image_size": 64,
    "policy": {"name": "act", "chunk": 20, "d_model": 128, "ff_dim": 512, "enc_layers": 2, "dec_layers": 1},
    "steps": 3000,  # ~230 ms a step here with two 64 px cameras and a rendering DataLoader worker
    "batch_size": 32,
    "lr": 3e-4,
    "rollouts": 50,
    "num_demos": 10,
    "generated": 200,
}

SE3 = {"name": "SE3Retarget"}
# Counterfactual episodes drawn once and cached (2 per SE3 demo), not online: on pick_place an online draw
# settles each resampled partition in MuJoCo for every item, and the one DataLoader worker a 2-core
# machine can spare then trains at 0.5 steps/s. Drawn with a lead of the chunk less one (what a Dataset
# sets by default; written out so that a row says what it trained on): what a donor gave is handed back
# to the source's own state a chunk before the arm acts on it. Until 2026-12-21 there was none, and no
# counterfactual item's chunk held a grasp (`lead_lowdim` below; docs/causal.md).
LEAD = PROFILE["policy"]["chunk"] - 1
CAUSAL = [{"name": "CausalResample", "num_per_episode": 2, "lead": LEAD}]
NO_LEAD = {**CAUSAL[0], "lead": 0}
# Image policies: the spatial-softmax backbone (on pick_place's 10 demos, 3,000 steps from scratch, 36 % of
# 50 rollouts where the grid backbone had 2 %), one token per camera and 6,000 steps: at the cost of 3,000
# steps with one token per keypoint, the 200 SE3 demos were learnt (44 % instead of 2 %; docs/results.md).
IMAGE_PROFILE = {"steps": 6000, "policy": {"backbone": "keypoints", "keypoint_tokens": "per_camera"}}
CROP = {"name": "ResizeCrop"}
JITTER = {"name": "ColorJitter", "for_task": True}
NOISE = {"name": "ProprioNoise", "std": 0.01}
PERMUTE = {"name": "ChannelPermutation"}
BLUR = {"name": "GaussianBlur"}
CODA = {"name": "CausalResample", "mode": "online", "validate": False, "coherent": False}
# The version of what CausalResample makes (its config's "output"): in the profile of every table with a
# counterfactual row, so that rows trained on counterfactuals made before a fix (until 2026-12-21 a cube
# let go at a phase's first step was taken out of the closed hand) are neither mixed with nor reused for
# those made after.
COUNTERFACTUALS = CausalResample().config()["output"]


def se3(n: int | None = None) -> dict:
    return {**SE3, "num_demos": n or PROFILE["generated"]}


# table -> (task, cameras, task_config, eval variants, {row: pipeline})
TABLES: dict[str, dict] = {
    "main": {
        "task": "stack_three",
        "cameras": ["agentview", "robot0_eye_in_hand"],
        "variants": ["in_distribution"],
        "rows": {
            "vanilla": [],
            "mimicgen": [se3(), CROP],
            "rocoda_wo_visual_causal": [se3(), NOISE],
            "rocoda_wo_visual": [se3(), *CAUSAL, NOISE],
            "rocoda_full": [se3(), *CAUSAL, CROP, JITTER, NOISE],  # jitter is off: colour is causal here
        },
    },
    "generalization": {
        "task": "pick_place",
        "cameras": ["agentview", "robot0_eye_in_hand"],
        "variants": ["in_distribution", "ood_texture", "ood_distractors"],
        "rows": {
            "vanilla": [],
            "resize_crop": [CROP],
            "channel_permutation": [PERMUTE],
            "gaussian_blur": [BLUR],
            "proprio_noise": [NOISE],
            "colour_jitter": [JITTER],
            "coda": [CODA],
            "mimicgen": [se3()],
            "rocoda_wo_visual": [se3(), *CAUSAL],
            "rocoda": [se3(), *CAUSAL, CROP, JITTER],
        },
    },
    "transport": {
        "task": "transport",
        "cameras": ["agentview"],
        "multi_view": ["agentview", "robot0_eye_in_hand", "robot1_eye_in_hand"],
        "variants": ["in_distribution"],
        "rows": {
            "none": [se3()],
            "channel_permutation": [se3(), PERMUTE],
            "colour_jitter": [se3(), JITTER],
            "proprio_noise": [se3(), NOISE],
            "resize_crop": [se3(), CROP],
            "counterfactual": [se3(), *CAUSAL],
        },
    },
    "scaling": {
        "task": "stack_three",
        "cameras": ["agentview", "robot0_eye_in_hand"],
        "variants": ["in_distribution"],
        "rows": {
            f"{n}_{'causal' if c else 'plain'}": [se3(n), *(CAUSAL if c else [])]
            for n in (10, 50, 100, 200, 1000)
            for c in (True, False)
        },
    },
    "regrasp": {
        "task": "stack_three",
        "cameras": ["agentview", "robot0_eye_in_hand"],
        # missed_grasp: every rollout's first grasp is made to miss (the cube slides 8 cm), so that what a
        # policy does after a failed grasp is seen in every rollout, not only in the few it misses.
        "variants": ["in_distribution", "missed_grasp"],
        "rows": {
            "gripper_factorised": [se3(), *CAUSAL],
            "gripper_not_factorised": [se3(), {**CAUSAL[0], "gripper": False}],
            # Openings from open to fully closed while nothing is held (the paper's "augmenting the
            # states of the gripper positions" in transition phases), and any recorded opening.
            "gripper_range": [se3(), {**CAUSAL[0], "gripper_openings": "range"}],
            "gripper_any_phase": [se3(), {**CAUSAL[0], "gripper_openings": "any_phase"}],
        },
    },
}
# The main table on the paper's other two tasks (colour is not causal there: the full row jitters colour).
for _task in ("coffee", "three_piece_assembly"):
    TABLES[f"main_{_task}"] = {**TABLES["main"], "task": _task, "rows": dict(TABLES["main"]["rows"])}
TABLES["scaling_coffee"] = {**TABLES["scaling"], "task": "coffee", "rows": dict(TABLES["scaling"]["rows"])}
# Not the paper's: which image backbone learns at this budget (pick_place, in distribution). Each row sets
# the backbone itself (`row_policy`), and SE3Retarget's action noise (MimicGen's 0.05) is varied once.
TABLES["backbone"] = {
    "task": "pick_place",
    "cameras": ["agentview", "robot0_eye_in_hand"],
    "variants": ["in_distribution"],
    "profile": {"steps": 3000},
    "rows": {
        "grid_10": [],
        "keypoints_10": [],
        "grid_se3_200": [se3()],
        "keypoints_se3_200": [se3()],
        "keypoints_se3_200_no_noise": [{**se3(), "action_noise": 0.0}],
        "keypoints_per_camera_10": [],
        "keypoints_per_camera_se3_200": [se3()],
    },
    "row_policy": {
        "grid_10": {"backbone": "grid"},
        "keypoints_10": {"backbone": "keypoints", "keypoint_tokens": "per_keypoint"},
        "grid_se3_200": {"backbone": "grid"},
        "keypoints_se3_200": {"backbone": "keypoints", "keypoint_tokens": "per_keypoint"},
        "keypoints_se3_200_no_noise": {"backbone": "keypoints", "keypoint_tokens": "per_keypoint"},
        "keypoints_per_camera_10": {"backbone": "keypoints", "keypoint_tokens": "per_camera"},
        "keypoints_per_camera_se3_200": {"backbone": "keypoints", "keypoint_tokens": "per_camera"},
    },
}
# The main table's rows for a low-dim policy (proprio and object poses, no cameras, so no visual rows):
# at CPU scale the image policy barely grasps in 3,000 steps, the low-dim one learns the subtasks.
TABLES["main_lowdim"] = {
    "task": "stack_three",
    "cameras": [],
    "variants": ["in_distribution"],
    "profile": {"steps": 6000},
    "rows": {
        "vanilla": [],
        "mimicgen": [se3()],
        "rocoda_wo_visual_causal": [se3(), NOISE],
        "rocoda_wo_visual": [se3(), *CAUSAL, NOISE],
    },
}
# The re-grasping comparison with the low-dim policy: it reaches the first grasp often enough at this budget
# for missed grasps, and what follows them, to be counted.
# The `_finger_lead` rows give a finger opening back one step before the source's arm touches anything
# (the built-in Panda's hand opens fully within a control step) instead of the lead's 19: with the lead
# alone no training step shows a closed hand told to open in the last 15 cm before the grasp, where a
# forced miss leaves the hand (`benchmarks/regrasp_coverage.py`).
FINGER_LEAD = 1
TABLES["regrasp_lowdim"] = {
    **TABLES["regrasp"],
    "cameras": [],
    "profile": {"steps": 6000},
    "rows": {
        **TABLES["regrasp"]["rows"],
        **{
            f"{row}_finger_lead": [
                se3(),
                {**CAUSAL[0], "gripper_openings": openings, "finger_lead": FINGER_LEAD},
            ]
            for row, openings in (("gripper_range", "range"), ("gripper_any_phase", "any_phase"))
        },
    },
}
# The scaling table with the low-dim policy, the same 6,000 steps at every dataset size.
TABLES["scaling_lowdim"] = {**TABLES["scaling"], "cameras": [], "profile": {"steps": 6000}}
TABLES["scaling_coffee_lowdim"] = {**TABLES["scaling_coffee"], "cameras": [], "profile": {"steps": 6000}}
# Not the paper's: the low-dim ACT with a token of the objects' positions relative to the end effector
# (`object_offsets`), beside the same rows without it. On coffee the plain policy closes its gripper
# where the pod is on average, not where it is (benchmarks/grasp_error.py; docs/results.md). The frames
# rows add a token of the gripper and each object in every object's frame (`object_frames`): with offsets
# alone the pod is let go off the holder by an amount that follows the machine's pose.
OFFSETS = {"object_offsets": True}
FRAMES = {"object_offsets": True, "object_frames": True}
TABLES["offsets_coffee_lowdim"] = {
    "task": "coffee",
    "cameras": [],
    "variants": ["in_distribution"],
    "profile": {"steps": 6000},
    "rows": {
        "200_plain": [se3(200)],
        "200_offsets": [se3(200)],
        "200_frames": [se3(200)],
        "1000_plain": [se3(1000)],
        "1000_offsets": [se3(1000)],
        "1000_frames": [se3(1000)],
    },
    "row_policy": {
        "200_offsets": OFFSETS,
        "200_frames": FRAMES,
        "1000_offsets": OFFSETS,
        "1000_frames": FRAMES,
    },
}
# The same token on stack_three, whose plain rows are scaling_lowdim's (200_plain there).
TABLES["offsets_lowdim"] = {
    **TABLES["offsets_coffee_lowdim"],
    "task": "stack_three",
    "rows": {"200_plain": [se3(200)], "200_offsets": [se3(200)]},
    "row_policy": {"200_offsets": OFFSETS},
}

# Not the paper's: counterfactual episodes drawn with and without the lead (`CausalResample(lead=...)`):
# with it, what a donor gave is handed back to the source's own state a chunk before the arm acts on it,
# and the chunks run on past the episode's cuts, so that the counterfactual items' chunks hold the grasps
# and releases (without it none holds a grasp: benchmarks/chunk_coverage.py).
TABLES["lead_lowdim"] = {
    "task": "stack_three",
    "cameras": [],
    "variants": ["in_distribution"],
    "profile": {"steps": 6000},
    "rows": {
        "200_plain": [se3(200)],
        "200_causal": [se3(200), NO_LEAD],
        "200_causal_lead": [se3(200), *CAUSAL],
        "200_causal_noise": [se3(200), NO_LEAD, NOISE],
        "200_causal_lead_noise": [se3(200), *CAUSAL, NOISE],
    },
}

# Before the tables: the low-dim ACT on 200 SE3Retarget demos of pick_place must succeed in at least half
# of 50 in-distribution rollouts (the bar; lerobot's ACT: 18 of 30 on the same kind of data).
# The seed of a row is the config's seed, which also draws the SE3 demos; the `_data0` (`_data1`) rows hold
# the data at those of seed 0 (1) (`data_seed`), so that their spread over seeds is the training's alone
# (initial weights, batch order, dropout) on one data set, like lerobot's run on the demos of one seed. The
# `_lerobot_recipe` row trains the compact ACT with lerobot 0.4.4's ACT defaults where the two have the
# same knob (4 encoder layers, 4 CVAE layers, 8 heads, feed-forward 3200, constant lr 1e-5); the rest
# (pre-norm layers, temporal ensembling) stays the compact ACT's. `_offsets` adds the compact ACT's
# object-offsets token (each object's position less the gripper's, from the same observations; not in
# lerobot's ACT), on seed 0's data or (without `_data0`) on each seed's own.
TABLES["sanity"] = {
    "task": "pick_place",
    "cameras": [],
    "variants": ["in_distribution"],
    "profile": {"steps": 6000},
    "rows": {
        "act_lowdim_se3_200": [se3()],
        "act_lowdim_se3_200_data0": [se3()],
        "act_lowdim_se3_200_data1": [se3()],
        "act_lowdim_se3_200_offsets_data0": [se3()],
        "act_lowdim_se3_200_offsets": [se3()],
        "act_lowdim_se3_200_lerobot_recipe_data0": [se3()],
    },
    "row_policy": {
        "act_lowdim_se3_200_offsets_data0": OFFSETS,
        "act_lowdim_se3_200_offsets": OFFSETS,
        "act_lowdim_se3_200_lerobot_recipe_data0": {
            "enc_layers": 4,
            "cvae_layers": 4,
            "heads": 8,
            "ff_dim": 3200,
        },
    },
    "row_config": {
        "act_lowdim_se3_200_data0": {"data_seed": 0},
        "act_lowdim_se3_200_data1": {"data_seed": 1},
        "act_lowdim_se3_200_offsets_data0": {"data_seed": 0},
        "act_lowdim_se3_200_lerobot_recipe_data0": {"data_seed": 0, "lr": 1e-5, "lr_schedule": "constant"},
    },
}
# The transport table has a single-view and a multi-view column: every row twice.
TABLES["transport"]["rows"] = {
    f"{row}_{view}": pipeline
    for row, pipeline in TABLES["transport"]["rows"].items()
    for view in ("single", "multi")
}

# The paper's numbers (success %, 3 seeds), for the report.
PAPER = {
    "main": {
        "vanilla": 0.33,
        "mimicgen": 57.0,
        "rocoda_wo_visual_causal": 58.7,
        "rocoda_wo_visual": 69.3,
        "rocoda_full": 71.3,
    },
    "main_coffee": {
        "vanilla": 0.0,
        "mimicgen": 44.3,
        "rocoda_wo_visual_causal": 45.0,
        "rocoda_wo_visual": 47.0,
        "rocoda_full": 49.3,
    },
    "main_three_piece_assembly": {
        "vanilla": 0.33,
        "mimicgen": 9.3,
        "rocoda_wo_visual_causal": 11.3,
        "rocoda_wo_visual": 13.7,
        "rocoda_full": 15.7,
    },
    "generalization": {
        "vanilla": (76.3, 64.0, 22.3),
        "resize_crop": (46.7, 53.0, 81.7),
        "channel_permutation": (3.0, 7.7, 2.3),
        "gaussian_blur": (4.7, 4.3, 11.3),
        "proprio_noise": (2.7, 3.3, 18.3),
        "colour_jitter": (96.0, 83.7, 81.3),
        "coda": (10.7, 6.3, 7.3),
        "mimicgen": (99.0, 99.0, 99.0),
        "rocoda_wo_visual": (100.0, 100.0, 99.3),
        "rocoda": (100.0, 100.0, 99.3),
    },
    "transport": {
        "none": (39, 79),
        "channel_permutation": (56, 92),
        "colour_jitter": (45, 83),
        "proprio_noise": (31, 84),
        "resize_crop": (71, 90),
        "counterfactual": (71, 94),
    },
    "scaling": {
        "10_causal": 0,
        "10_plain": 0,
        "50_causal": 0,
        "50_plain": 0,
        "100_causal": 0,
        "100_plain": 1,
        "200_causal": 30,
        "200_plain": 10,
        "1000_causal": 70,
        "1000_plain": 63,
    },
    "scaling_coffee": {
        "10_causal": 0,
        "10_plain": 0,
        "50_causal": 4,
        "50_plain": 9,
        "100_causal": 12,
        "100_plain": 9,
        "200_causal": 23,
        "200_plain": 21,
        "1000_causal": 50,
        "1000_plain": 47,
    },
}


def profile_of(args) -> dict:
    p = copy.deepcopy(PROFILE)
    if args.steps:
        p["steps"] = args.steps
    if args.rollouts:
        p["rollouts"] = args.rollouts
    if args.image_size:
        p["image_size"] = args.image_size
    return p


def table_profile(name: str, profile: dict, args) -> dict:
    """The profile of one table: the shared one with the table's own settings (unless given on the
    command line)."""
    p = copy.deepcopy(profile)
    spec = TABLES[name]
    # What changed since a table's first records is part of its profile where it applies, so that records
    # made before never mix with those made after.
    if spec["cameras"]:
        p["policy"].update(IMAGE_PROFILE["policy"])
        if args.steps is None:
            p["steps"] = IMAGE_PROFILE["steps"]
    for k, v in spec.get("profile", {}).items():
        if getattr(args, k, None) is None:
            p[k] = v
    if "missed_grasp" in spec["variants"]:  # evaluated since 2026-12-17: older records lack it
        p["variants"] = list(spec["variants"])
        # The perturbation, and that reopening and grasping are counted from the forced miss on.
        p["forced_miss"] = {"distance": 0.08, "near": 0.05, "counted": "after the miss"}
    entries = [t for r in spec["rows"].values() for t in r]
    if any(t["name"] == "CausalResample" and t.get("mode") != "online" for t in entries):
        p["causal"] = {"mode": "episode", "num_per_episode": CAUSAL[0]["num_per_episode"], "lead": LEAD}
    if any(t["name"] == "CausalResample" for t in entries):
        p["counterfactuals"] = COUNTERFACTUALS
    return p


def digest(data) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]


def row_config(table_name: str, row: str, seed: int, profile: dict, cache_dir: str | None) -> TrainConfig:
    spec = TABLES[table_name]
    cameras = spec["cameras"]
    if table_name == "transport" and row.endswith("_multi"):
        cameras = spec["multi_view"]
    pipeline = copy.deepcopy(spec["rows"][row])
    online = any(t.get("mode") == "online" for t in pipeline)
    return TrainConfig.from_dict(
        {
            "source": {"task": spec["task"], "num_demos": profile["num_demos"], "seed": 0},
            "pipeline": pipeline,
            "cameras": list(cameras),
            "image_size": profile["image_size"],
            "policy": {**profile["policy"], **spec.get("row_policy", {}).get(row, {})},
            "steps": profile["steps"],
            "batch_size": profile["batch_size"],
            "lr": profile["lr"],
            "num_workers": 1,
            "num_build_workers": 2,
            # Rows whose states are fixed render their frames once (the same frames, fewer CPU minutes).
            "frame_cache": bool(cameras) and not online,
            "checkpoint_every": max(100, profile["steps"] // 6),
            "seed": seed,
            "cache_dir": cache_dir,
            **spec.get("row_config", {}).get(row, {}),  # a row's own training settings (the sanity rows)
        },
        where=f"{table_name}/{row}",
    )


def read_store(path: Path, superseded: bool = False) -> list[dict]:
    """The store's records. A record marked `superseded` (a library change made its data out of date; the
    mark says which) stays in the file as history but is left out unless asked for: a rerun trains its
    (table, row, seed) again, and neither a twin search nor the report uses it."""
    if not path.is_file():
        return []
    records = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                print(f"warning: {path}:{n} is not a JSON record (skipped)", file=sys.stderr)
                continue
            if superseded or not record.get("superseded"):
                records.append(record)
    return records


def append_record(path: Path, record: dict) -> None:
    """One line, written with a single write and fsynced: a killed run leaves whole lines only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    line = (json.dumps(record, sort_keys=True) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


def trained_twin(records: list[dict], table_name: str, row: str, seed: int, cfg, device: str) -> dict | None:
    """A record whose run trained this very config to the end: the same (table, row, seed) under a
    profile that changed only the evaluation (e.g. a new variant), or another table's row with the same
    data, policy and steps (scaling_lowdim's 200_plain is main_lowdim's mimicgen). Training is
    deterministic, so that checkpoint is evaluated instead of trained again; this one's own record first.
    A row with counterfactuals takes only a run whose counterfactuals were made as they are now (the same
    config can have given other data before a fix to CausalResample), with the same lead."""
    want = _explicit_lead(json.loads(json.dumps(cfg.to_dict())), LEAD)  # as train() wrote it
    counterfactual = any(t.get("name") == "CausalResample" for t in want.get("pipeline", []))
    own = [r for r in records if (r["table"], r["row"]) == (table_name, row)]
    others = [r for r in records if (r["table"], r["row"]) != (table_name, row)]
    for r in [*reversed(own), *reversed(others)]:
        if (r["seed"], r.get("device")) != (seed, device):
            continue
        if counterfactual and r["profile"].get("counterfactuals") != COUNTERFACTUALS:
            continue
        run = Path(r["run_dir"])
        # A run folder's config without a lead was written before leads existed: drawn without one. (Not
        # the record's profile: a record of today's profile can have evaluated such an older run.)
        try:
            same = _explicit_lead(json.loads((run / "config.json").read_text()), 0) == want
            summary = json.loads((run / "summary.json").read_text())
        except (OSError, ValueError):
            continue
        if same and summary.get("steps") == cfg.steps and Path(summary.get("checkpoint", "")).is_file():
            return {**r, "summary": summary}
    return None


def _explicit_lead(config: dict, unset: int) -> dict:
    """A run config with every episode-mode CausalResample's lead written out (`unset` where it has none:
    what the library drew with when the run was made)."""
    for t in config.get("pipeline", []):
        if t.get("name") == "CausalResample" and t.get("mode", "episode") == "episode":
            t.setdefault("lead", unset)
    return config


def logged_training_seconds(run_dir: Path) -> float:
    """Training seconds a run's log holds from earlier sessions: each session logs the seconds since it
    started, so the log is a run of increasing values per session, and the sessions' last values add up
    (steps after a session's last log line are not counted: at most `LOG_EVERY` of them)."""
    path = run_dir / "train_log.jsonl"
    if not path.is_file():
        return 0.0
    total, last = 0.0, 0.0
    for line in path.read_text().splitlines():
        try:
            seconds = float(json.loads(line)["seconds"])
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short by a kill
        if seconds < last:
            total += last
        last = seconds
    return total + last


def run_one(table_name, row, seed, profile, args, store: Path) -> dict:
    cfg = row_config(table_name, row, seed, profile, args.cache_dir)
    key = digest({"profile": profile, "config": cfg.to_dict() | {"cache_dir": None}})
    run_dir = Path(args.work) / table_name / row / f"seed{seed}-{key}"
    twin = None
    if not run_dir.exists():
        twin = trained_twin(read_store(store), table_name, row, seed, cfg, args.device)
    if twin is not None:
        run_dir, summary, train_min = Path(twin["run_dir"]), twin["summary"], twin["minutes"]["train"]
    else:
        earlier = logged_training_seconds(run_dir)  # a resumed run's earlier sessions
        started = time.perf_counter()
        summary = train(cfg, run_dir, progress=not args.quiet, device=args.device)
        train_min = (time.perf_counter() - started + earlier) / 60
    evals = {}
    eval_started = time.perf_counter()
    for variant in TABLES[table_name]["variants"]:
        evals[variant] = evaluate(
            summary["checkpoint"],
            rollouts=profile["rollouts"],
            seed=1000 + seed,
            variant=variant,
            device=args.device,
            progress=not args.quiet,
        )
    record = {
        "table": table_name,
        "row": row,
        "seed": seed,
        "profile": profile,
        "profile_digest": digest(profile),
        "config_digest": key,
        "run_dir": str(run_dir),
        "train": {k: summary[k] for k in ("steps", "train_steps_per_s", "final_loss", "parameters", "data")},
        "eval": {
            v: {
                k: e[k]
                for k in (
                    "success_rate",
                    "signal_rates",
                    "regrasp_rate",
                    "rollouts",
                    "rollout_steps_per_s",
                    "mean_steps",
                    "perturbed_rate",
                    "reopened_rate_when_perturbed",
                    "opened_rate_when_perturbed",
                    "regrasp_rate_when_perturbed",
                )
                if k in e
            }
            for v, e in evals.items()
        },
        "minutes": {"train": train_min, "eval": (time.perf_counter() - eval_started) / 60},
        "device": args.device,
        **(
            {
                "train_reused_from": twin["profile_digest"],
                "train_reused_row": f"{twin['table']}/{twin['row']}",
            }
            if twin is not None
            else {}
        ),
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
    }
    append_record(store, record)
    return record


CELL_NOTE = (
    "A success cell is the mean over seeds ± their population standard deviation (numpy's default,"
    " ddof 0), then the number of seeds.\n\n"
)


def mean_std(values: list[float]) -> str:
    if not values:
        return "-"
    pct = [100 * v for v in values]
    text = f"{np.mean(pct):.1f}"
    return text + (f" ± {np.std(pct):.1f}" if len(pct) > 1 else "") + f" (n={len(pct)})"


BEFORE_FIX = "_before_fix"  # the suffix of a table's section and pictures from the earlier counterfactuals


def has_counterfactuals(table_name: str, row: str) -> bool:
    return any(t["name"] == "CausalResample" for t in TABLES[table_name]["rows"].get(row, []))


def earlier_profiles(profile: dict) -> dict[str, dict]:
    """The same profile as it was before each change to how counterfactuals are made, by the suffix of
    its report section: WITHOUT_LEAD (after the fix of 2026-12-21, drawn without a lead) and BEFORE_FIX
    (before that fix). Empty for a profile without counterfactuals."""
    if "counterfactuals" not in profile:
        return {}
    without_lead = copy.deepcopy(profile)
    if "causal" in without_lead:
        without_lead["causal"].pop("lead", None)
    before_fix = {k: v for k, v in without_lead.items() if k != "counterfactuals"}
    return {WITHOUT_LEAD: without_lead, BEFORE_FIX: before_fix}


def stands_for(record: dict, profile: dict) -> bool:
    """Whether a record of an earlier profile (`earlier_profiles`) stands for `profile`: its row has no
    counterfactuals, so its configuration is what it would be now (on the host it was trained on, the
    same checkpoint)."""
    if record["table"] not in TABLES or record["row"] not in TABLES[record["table"]]["rows"]:
        return False
    if has_counterfactuals(record["table"], record["row"]):
        return False
    return record["profile"] != profile and record["profile"] in earlier_profiles(profile).values()


WITHOUT_LEAD = (
    "_without_lead"  # the suffix of a table's section and pictures from counterfactuals without a lead
)


def _is_current(profile: dict) -> bool:
    """Whether a profile's counterfactuals are made as they are now: today's version, with the lead."""
    return profile.get("counterfactuals") == COUNTERFACTUALS and profile.get("causal", {}).get("lead") == LEAD


def profile_groups(recs: list[dict]) -> list[tuple[str, list[dict]]]:
    """A table's records as the report shows them: ("", the current profile's records) and, for each of
    its earlier profiles that has records (`earlier_profiles`), (its suffix, those). The current profile:
    that of the latest record whose counterfactuals are made as now, else that of the latest record (one
    profile per section). The current group takes the records of rows without counterfactuals from the
    earlier profiles (`stands_for`) where it has none of its own for that (row, seed); they are marked
    `carried`."""
    if not recs:
        return []
    pool = [r for r in recs if _is_current(r["profile"])] or recs
    current = [r for r in pool if r["profile_digest"] == pool[-1]["profile_digest"]]
    prof = current[0]["profile"]
    own = {(r["row"], r["seed"]) for r in current}
    carried: dict[tuple[str, int], dict] = {}
    for r in recs:
        if (r["row"], r["seed"]) not in own and stands_for(r, prof):
            carried[r["row"], r["seed"]] = {**r, "carried": True}  # the latest of each (row, seed)
    groups = [("", current + list(carried.values()))]
    for suffix, earlier in earlier_profiles(prof).items():
        if earlier != prof and (group := [r for r in recs if r["profile"] == earlier]):
            groups.append((suffix, group))
    return groups


def report_tables(records: list[dict], profile_digests: set[str] | None) -> tuple[str, dict]:
    """Markdown of every table that has records (only those of `profile_digests` where given), and the
    chart groups (a table's name, with BEFORE_FIX for its records on the earlier counterfactuals)."""
    parts, charts = [], {}
    for name, spec in TABLES.items():
        selected = [
            r
            for r in records
            if r["table"] == name and (profile_digests is None or r["profile_digest"] in profile_digests)
        ]
        for suffix, recs in profile_groups(selected):
            part, charts[name + suffix] = _table_section(name, spec, recs, suffix)
            parts.append(part)
    return "\n\n".join(parts), charts


def _table_section(name: str, spec: dict, recs: list[dict], suffix: str) -> tuple[str, list]:
    """One table's section of the report (its records of one profile) and its chart's bars."""
    variants = spec["variants"]
    header = [
        "row",
        *(f"success % {v}" for v in variants),
        "paper %",
        "subtasks reached % (in distribution)",
        "re-grasp %",
        *(
            [
                "first grasp made to miss %",
                "reopened % after it",
                "fingers open % after it",
                "re-grasp % after it",
            ]
            if "missed_grasp" in variants
            else []
        ),
        "train min",
        "eval min",
    ]
    rows, success, reached = [], [], {}
    for row in spec["rows"]:
        rr = [r for r in recs if r["row"] == row]
        if not rr:
            continue
        cells = [row]
        for v in variants:
            cells.append(mean_std([r["eval"][v]["success_rate"] for r in rr if v in r["eval"]]))
        cells.append(_paper(name, row))
        signals = rr[0]["eval"]["in_distribution"]["signal_rates"]
        cells.append(", ".join(f"{s} {_signal_pct(rr, s):.0f}" for s in signals))
        cells.append(f"{100 * np.mean([r['eval']['in_distribution']['regrasp_rate'] for r in rr]):.0f}")
        if "missed_grasp" in variants:
            missed = [r["eval"]["missed_grasp"] for r in rr if "missed_grasp" in r["eval"]]
            cells.append(mean_std([m["perturbed_rate"] for m in missed]))
            cells.append(mean_std([m["reopened_rate_when_perturbed"] for m in missed]))
            # Records since 2026-12-24 only: the fingers wider than the target again (sim.aperture).
            cells.append(
                mean_std(
                    [m["opened_rate_when_perturbed"] for m in missed if "opened_rate_when_perturbed" in m]
                )
            )
            cells.append(mean_std([m["regrasp_rate_when_perturbed"] for m in missed]))
        cells.append(f"{np.mean([r['minutes']['train'] for r in rr]):.1f}")
        cells.append(f"{np.mean([r['minutes']['eval'] for r in rr]):.1f}")
        rows.append(cells)
        rate = float(np.mean([r["eval"]["in_distribution"]["success_rate"] for r in rr]))
        success.append((row, 100 * rate))
        reached[row] = {sig: _signal_pct(rr, sig) for sig in signals}
    prof = recs[0]["profile"]  # a record of the section's own profile (`profile_groups` puts them first)
    carried = [row for row in spec["rows"] if any(r.get("carried") and r["row"] == row for r in recs)]
    backbone = "per-row" if "row_policy" in spec else prof["policy"].get("backbone", "grid")
    backbone += " backbone"
    if backbone == "keypoints backbone":
        per = prof["policy"].get("keypoint_tokens", "per_keypoint").replace("per_", "")
        backbone += f", one token per {per},"
    title = f"## {name} ({spec['task']}, cameras {', '.join(spec['cameras']) or 'none: low-dim'})"
    if suffix == BEFORE_FIX:
        title += (
            ", on the counterfactuals made before the fix of 2026-12-21 (a released cube was taken "
            "out of the closed hand; docs/causal.md)"
        )
    elif suffix == WITHOUT_LEAD:
        title += (
            ", on counterfactuals drawn without a lead (2026-12-21, after the fix: no counterfactual "
            "item's chunk held a grasp; docs/causal.md)"
        )
    part = (
        title + "\n\n"
        f"Profile: ACT d_model {prof['policy']['d_model']}, chunk {prof['policy']['chunk']}, "
        f"{prof['steps']} steps of batch {prof['batch_size']}, "
        + (f"{prof['image_size']} px images ({backbone} trained from scratch), " if spec["cameras"] else "")
        + (
            f"{prof['causal']['num_per_episode']} counterfactual episodes per demo drawn once, "
            if "causal" in prof
            else ""
        )
        + f"{prof['rollouts']} rollouts per (row, seed)"
        + ". Success: task success at any step of the horizon; the last checkpoint. "
        + CELL_NOTE
        + (
            f"Rows without counterfactuals ({', '.join(carried)}) are shown, where this profile has no "
            "record of their own for a seed, by their records from before the counterfactuals' fix or "
            "lead of 2026-12-21: the same configuration, which neither changed (trained again on "
            "another host, a row differs by that host's arithmetic: 50_plain seed 0 of scaling_lowdim "
            "grasped the first cube in 32 % instead of 34 %).\n\n"
            if carried
            else ""
        )
        + _machines_line(recs)
        + table(header, rows)
    )
    return part, _chart_bars(success, reached)


def _machines_line(recs: list[dict]) -> str:
    """Where the table's records were made (the report's own "Measured on" names only the machine that
    wrote it); train and eval minutes compare only between records of one machine."""
    days: dict[str, list[str]] = {}
    for r in recs:
        where, _, day = r.get("machine", "unknown machine").rpartition(", ")
        if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", day):  # a machine line without a date
            where, day = r.get("machine", "unknown machine"), "undated"
        days.setdefault(where, []).append(day)
    listed = "; ".join(
        f"{where} ({len(d)} record{'s' if len(d) > 1 else ''}, {', '.join(sorted(set(d)))})"
        for where, d in days.items()
    )
    return f"Trained and evaluated on: {listed}.\n\n"


def _chart_bars(success: list[tuple[str, float]], reached: dict[str, dict[str, float]]) -> list:
    """Each row's task success and, beside it, the subtask whose reach differs most between the rows
    (the one that tells the rows apart where task success is rare or a first subtask is always reached)."""
    signals = {sig for per_row in reached.values() for sig in per_row}
    spread = {sig: np.ptp([per_row.get(sig, 0.0) for per_row in reached.values()]) for sig in sorted(signals)}
    telling = max(spread, key=spread.get) if spread else None
    bars = []
    for row, pct in success:
        bars.append((row, pct))
        if telling is not None:
            bars.append((f"{row}: {telling}", reached[row].get(telling, 0.0)))
    return bars


def scaling_curves(records: list[dict]) -> list[Path]:
    """For each scaling table with records (its latest profile, as the report): success and the first
    subtask against the number of demos, with and without counterfactuals, beside the paper's success."""
    paths = []
    for name, spec in TABLES.items():
        if not name.startswith("scaling"):
            continue
        for suffix, recs in profile_groups([r for r in records if r["table"] == name]):
            paths.append(_scaling_curve(name, spec, recs, suffix))
    return paths


def _scaling_curve(name: str, spec: dict, recs: list[dict], suffix: str) -> Path:
    """One scaling table's curve from its records of one profile (`profile_groups`)."""
    sizes = sorted({int(row.split("_")[0]) for row in spec["rows"]})
    first = make_task(spec["task"]).subtasks[0].signal
    series = []
    paper = PAPER.get(name.removesuffix("_lowdim"), {})
    for colour, kind in enumerate(("causal", "plain")):
        series.append(
            (f"{kind}: success", [_row_pct(recs, f"{n}_{kind}", None) for n in sizes], colour, "solid")
        )
        if first:
            subtask = [_row_pct(recs, f"{n}_{kind}", first) for n in sizes]
            series.append((f"{kind}: {first}", subtask, colour, "thin"))
        if paper:
            series.append(
                (f"{kind}: success, paper", [paper.get(f"{n}_{kind}") for n in sizes], colour, "dashed")
            )
    policy = "low-dim" if not spec["cameras"] else "image"
    before = {
        BEFORE_FIX: ", counterfactuals before the fix",
        WITHOUT_LEAD: ", counterfactuals without a lead",
    }.get(suffix, "")
    return line_chart(
        f"paper_{name}_curve{suffix}",
        f"{name} ({spec['task']}, {policy} ACT{before}): in-distribution % against source demos",
        sizes,
        series,
        "%",
        note="x: demos SE3Retarget generates from the 10 sources (log scale); dashed: the paper's",
    )


def _row_pct(records: list[dict], row: str, signal: str | None) -> float | None:
    """A row's mean in-distribution success (signal None) or signal rate in %, None without records."""
    ev = [r["eval"]["in_distribution"] for r in records if r["row"] == row]
    if not ev:
        return None
    return 100 * float(
        np.mean([e["success_rate"] if signal is None else e["signal_rates"].get(signal, 0) for e in ev])
    )


def _signal_pct(records: list[dict], signal: str) -> float:
    return 100 * float(
        np.mean([r["eval"]["in_distribution"]["signal_rates"].get(signal, 0) for r in records])
    )


def _paper(name: str, row: str) -> str:
    base = row.rsplit("_", 1)[0] if name == "transport" else row
    if name.endswith("_lowdim"):  # compared with the image table's paper numbers
        name = name.removesuffix("_lowdim")
    value = PAPER.get(name, {}).get(base)
    if value is None:
        return "-"
    if name == "transport":
        return str(value[0 if row.endswith("single") else 1])
    if isinstance(value, tuple):
        return " / ".join(f"{v:g}" for v in value)
    return f"{value:g}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--table", choices=sorted(TABLES), action="append", default=[])
    parser.add_argument("--rows", default="", help="comma-separated rows (default: all)")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--rollouts", type=int, default=None)
    parser.add_argument("--image-size", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--work", default=None, help="run folders (default: ~/.cache/rocoda_torch/paper_runs)"
    )
    parser.add_argument("--cache-dir", default=None, help="the Dataset cache (default: rocoda's)")
    parser.add_argument("--store", default=None)
    parser.add_argument("--report", action="store_true", help="only write the report from the store")
    parser.add_argument("--quick", action="store_true", help="one row, one seed, a few hundred steps")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.table = args.table or ["main"]
        args.rows = args.rows or "mimicgen"
        args.seeds = "0"
        args.steps = args.steps or 300
        args.rollouts = args.rollouts or 10
    if not args.report:
        try:  # before hours of work, not at the first row's training
            args.device = str(resolve_device(args.device, "--device"))
        except ConfigError as exc:
            parser.error(str(exc))
    scratch = tempfile.TemporaryDirectory() if args.quick else None  # --quick measures afresh every time
    if args.work is None:
        args.work = scratch.name if scratch else str(Path.home() / ".cache" / "rocoda_torch" / "paper_runs")
    store = Path(args.store) if args.store else (Path(scratch.name) / "quick.jsonl" if scratch else STORE)
    profile = profile_of(args)
    # A table's records carry its own profile's digest (the shared profile with the table's settings).
    run_digests = {digest(table_profile(name, profile, args)) for name in args.table or ["main"]}
    if not args.report:
        for name in args.table or ["main"]:
            rows = [r for r in args.rows.split(",") if r] or list(TABLES[name]["rows"])
            unknown = [r for r in rows if r not in TABLES[name]["rows"]]
            if unknown:
                parser.error(f"table {name} has no rows {unknown}; its rows are {list(TABLES[name]['rows'])}")
            prof = table_profile(name, profile, args)
            for seed in (int(s) for s in args.seeds.split(",")):
                for row in rows:
                    records = read_store(store)
                    done = {(r["table"], r["row"], r["seed"], r["profile_digest"]) for r in records}
                    if (name, row, seed, digest(prof)) in done:
                        continue
                    if any(
                        (r["table"], r["row"], r["seed"], r.get("device")) == (name, row, seed, args.device)
                        and stands_for(r, prof)
                        for r in records
                    ):
                        print(
                            f"{name}/{row}/seed{seed}: no counterfactuals, "
                            "its record from before the fix stands"
                        )
                        continue
                    rec = run_one(name, row, seed, prof, args, store)
                    print(
                        f"{name}/{row}/seed{seed}: success "
                        f"{rec['eval']['in_distribution']['success_rate']:.2f} "
                        f"(train {rec['minutes']['train']:.1f} min, eval {rec['minutes']['eval']:.1f} min)",
                        flush=True,
                    )
    records = read_store(store)
    body, charts = report_tables(records, run_digests if args.quick else None)
    results = {}
    ran = [r for r in records if r["profile_digest"] in run_digests]
    if args.quick and ran:
        last = ran[-1]
        results = {
            "train_steps_per_s": last["train"]["train_steps_per_s"],
            "rollout_steps_per_s": last["eval"]["in_distribution"]["rollout_steps_per_s"],
            "success_rate": last["eval"]["in_distribution"]["success_rate"],
        }
    else:
        for name, bars in charts.items():
            bar_chart(
                f"paper_{name}",
                f"{name}: in-distribution success and the subtask that differs most between rows (%)",
                [("", bars)],
                "%",
                note="bars: task success; ': <signal>' bars: how often that subtask was reached",
            )
        scaling_curves(records)
    report("paper_tables", "The paper's tables at CPU scale", body or "No records yet.", results, args.quick)
    if not args.quick and not results:
        for name in charts:
            print(f"RESULT tables_with_records_{name}=1")
    if args.quick and not math.isfinite(results.get("success_rate", math.nan)):
        sys.exit(1)


if __name__ == "__main__":
    main()
