"""AugmentedDemoDataset throughput: samples/s through a real DataLoader with on-the-fly rendering of one
84x84 camera for num_workers 0, 1, 2, beside reading pre-rendered frames from an HDF5 file and beside a bare
`mujoco.Renderer` in the same run; resident memory per worker."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import tempfile
import time
from pathlib import Path

import h5py
import mujoco
import numpy as np
import torch
from _plot import bar_chart
from _report import report, table
from torch.utils.data import DataLoader, Dataset, default_collate
from torchvision.transforms.v2 import functional as F

from rocoda_torch.datasets import AugmentedDemoDataset
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import (
    CausalResample,
    ChannelPermutation,
    ColorJitter,
    GaussianBlur,
    ProprioNoise,
    ResizeCrop,
)
from rocoda_torch.transforms.sample import shift_hue

SIZE = 84
BATCH = 32
REPEATS = 3


class PreRendered(Dataset):
    """The same items' frames read from an HDF5 file (one h5py handle per worker process)."""

    def __init__(self, path: Path, actions: np.ndarray) -> None:
        self.path, self.actions, self._file, self._pid = path, actions, None, None

    def __len__(self) -> int:
        return len(self.actions)

    def __getitem__(self, i: int) -> dict:
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
        img = torch.from_numpy(self._file["frames"][i]).permute(2, 0, 1).float().div(255)
        return {"image": img[None], "actions": torch.as_tensor(self.actions[i], dtype=torch.float32)}


def children_memory_mb() -> list[tuple[float, float]]:
    """(RSS, USS) in MB of each child process: USS (private pages) is what a worker adds; RSS also
    counts the libraries and copy-on-write pages it shares with the main process and other workers."""
    me = os.getpid()
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            status = Path(f"/proc/{pid}/status").read_text()
            rollup = Path(f"/proc/{pid}/smaps_rollup").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        if int(fields.get("PPid", "0").strip()) != me or "VmRSS" not in fields:
            continue
        kb = {
            k: int(v.split()[0]) for k, v in (ln.split(":", 1) for ln in rollup.splitlines()[1:] if ":" in ln)
        }
        out.append(
            (int(fields["VmRSS"].split()[0]) / 1024, (kb["Private_Clean"] + kb["Private_Dirty"]) / 1024)
        )
    return out


def warmup_batches(workers: int) -> int:
    """Batches not timed: each worker's first (it builds its scene) and what it prefetches meanwhile."""
    return 1 + 2 * workers


def throughput(ds: Dataset, workers: int, order: np.ndarray) -> tuple[float, list[float], float]:
    """Samples/s over the items `order` names (the warm-up batches not timed), the workers' resident
    memory, and the share of one core the main process used meanwhile (receiving batches from workers
    costs it CPU that, on this 2-core machine, the workers then lack)."""
    warm = warmup_batches(workers)
    batches = len(order) // BATCH - warm
    loader = DataLoader(
        ds, batch_size=BATCH, sampler=order.tolist(), num_workers=workers, persistent_workers=workers > 0
    )
    it = iter(loader)
    for _ in range(warm):
        next(it)
    rss = children_memory_mb()
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(batches):
        next(it)
    wall = time.perf_counter() - start
    main_cpu = (time.process_time() - cpu) / wall
    del it, loader
    return batches * BATCH / wall, rss, main_cpu


class BareRenderer:
    """A bare `mujoco.Renderer` on the dataset's model, with its own MjData: the yardstick."""

    def __init__(self, ds: AugmentedDemoDataset) -> None:
        self.model = ds._scene_env().model
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, SIZE, SIZE)

    def seconds(self, states: list[np.ndarray]) -> float:
        m, d, r, nq = self.model, self.data, self.renderer, self.model.nq
        start = time.perf_counter()
        for s in states:
            d.qpos[:] = s[1 : 1 + nq]
            d.qvel[:] = s[1 + nq :]
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera="agentview")
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            r.render()
        return time.perf_counter() - start


def paired_batches(ds: AugmentedDemoDataset, batches: int, rng: np.random.Generator) -> dict[str, list]:
    """Seconds per batch of bare rendering, of our 0-worker DataLoader, and of the same items made one
    by one (`ds[i]` each, then collated), batch by batch on the same items (a frame's cost depends on what
    is in view), in rotating order: this machine's speed drifts from second to second, so only times
    taken side by side are compared."""
    items = (batches + 1) * BATCH
    order = np.concatenate([rng.permutation(len(ds)) for _ in range(-(-items // len(ds)))])[:items]
    loader = iter(DataLoader(ds, batch_size=BATCH, sampler=order.tolist(), num_workers=0))
    bare = BareRenderer(ds)
    bare.seconds([ds.item_states(int(i))[-1] for i in order[:BATCH]])  # warm up both
    next(loader)

    def one_by_one(chosen: np.ndarray) -> float:
        start = time.perf_counter()
        default_collate([ds[int(i)] for i in chosen])
        return time.perf_counter() - start

    def ours() -> float:
        start = time.perf_counter()
        next(loader)
        return time.perf_counter() - start

    times: dict[str, list] = {"bare": [], "ours": [], "one_by_one": []}
    for k in range(1, batches + 1):
        chosen = order[k * BATCH : (k + 1) * BATCH]
        states = [ds.item_states(int(i))[-1] for i in chosen]
        runs = {
            "bare": lambda s=states: bare.seconds(s),
            "ours": ours,
            "one_by_one": lambda c=chosen: one_by_one(c),
        }
        names = list(runs)
        for name in names[k % 3 :] + names[: k % 3]:
            times[name].append(runs[name]())
    bare.renderer.close()
    return times


def transform_costs(ds: AugmentedDemoDataset, repeats: int) -> list[list[str]]:
    """Microseconds per item of each sample-stage transform on the dataset's items (here: one 84x84
    camera, one frame), with one torch thread as in a DataLoader worker (torch sets that there; on
    tensors this small a second thread only adds its wake-up time)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _transform_costs(ds, repeats)
    finally:
        torch.set_num_threads(threads)


def _transform_costs(ds: AugmentedDemoDataset, repeats: int) -> list[list[str]]:
    items = [ds.canonical_item(i) for i in range(0, len(ds), max(1, len(ds) // 16))][:16]
    rows = []
    for label, t in (
        ("ResizeCrop() (scale 0.85-1)", ResizeCrop()),
        ("ColorJitter(0.3, 0.3, 0.3, hue=0.05)", ColorJitter(0.3, 0.3, 0.3, 0.05)),
        ("ColorJitter(0.3, 0.3, 0.3), no hue", ColorJitter(0.3, 0.3, 0.3, 0.0)),
        ("GaussianBlur() (5x5, sigma 0.1-2)", GaussianBlur()),
        ("ChannelPermutation()", ChannelPermutation()),
        ("ProprioNoise(0.01)", ProprioNoise(0.01)),
    ):
        for k, item in enumerate(items):
            item["generator"] = torch.Generator().manual_seed(k)
        t(items[0])
        start = time.perf_counter()
        for _ in range(repeats):
            for item in items:
                t(item)
        rows.append([label, f"{(time.perf_counter() - start) / (repeats * len(items)) * 1e6:,.0f}"])
    # The hue step alone, ours beside torchvision's adjust_hue, on the same frames.
    frames = [item["images"][ds.cameras[0]] for item in items]
    for label, hue in (
        ("hue step: shift_hue (ours)", shift_hue),
        ("hue step: torchvision adjust_hue", F.adjust_hue),
    ):
        hue(frames[0], 0.03)
        start = time.perf_counter()
        for _ in range(repeats):
            for frame in frames:
                hue(frame, 0.03)
        rows.append([label, f"{(time.perf_counter() - start) / (repeats * len(frames)) * 1e6:,.0f}"])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    batches = 6 if args.quick else 30
    rng = np.random.default_rng(0)
    demos, _ = collect_expert_demos("stack_three", 10, seed=0, cameras=())
    cache = tempfile.mkdtemp()
    plain = AugmentedDemoDataset(
        demos, [], cameras=["agentview"], image_size=SIZE, action_horizon=10, cache_dir=cache, progress=False
    )
    augmented = AugmentedDemoDataset(
        demos,
        [CausalResample(mode="online"), ResizeCrop(), ProprioNoise(0.01)],
        cameras=["agentview"],
        image_size=SIZE,
        action_horizon=10,
        cache_dir=cache,
        progress=False,
    )
    frames_path = Path(cache) / "frames.hdf5"
    all_states = np.concatenate([e.states for e in plain.episodes])
    env = plain._scene_env()
    with h5py.File(frames_path, "w") as f:
        data = f.create_dataset(
            "frames", (len(all_states), SIZE, SIZE, 3), dtype=np.uint8, chunks=(1, SIZE, SIZE, 3)
        )
        for i, s in enumerate(all_states):
            env.scene.set_state(s)
            data[i] = env.scene.render("agentview", SIZE, SIZE)
    pre = PreRendered(frames_path, np.concatenate([np.asarray(e.actions) for e in plain.episodes]))

    rows, results, main_cpu_of, chart = [], {}, {}, {}
    for name, ds in (
        ("on-the-fly rendering", plain),
        ("+ online CausalResample, crop, noise", augmented),
        ("pre-rendered frames (HDF5)", pre),
    ):
        for workers in (0, 1, 2):
            items = (batches + warmup_batches(workers)) * BATCH
            # Median of REPEATS runs on different items: single runs on this VM vary by a third.
            runs = [throughput(ds, workers, rng.permutation(len(ds))[:items]) for _ in range(REPEATS)]
            rate, rss, main_cpu = sorted(runs, key=lambda run: run[0])[REPEATS // 2]
            memory = "-"
            if rss:
                memory = f"{np.mean([r for r, _ in rss]):.0f} / {np.mean([u for _, u in rss]):.0f}"
            rows.append(
                [
                    name,
                    workers,
                    f"{rate:,.0f}",
                    f"{rate / max(workers, 1):,.0f}",
                    memory,
                    f"{100 * main_cpu:.0f} %" if workers else "-",
                ]
            )
            chart.setdefault(name, []).append((f"{workers} workers" if workers != 1 else "1 worker", rate))
            if ds is plain:
                results[f"samples_per_s_w{workers}"] = rate
                main_cpu_of[workers] = main_cpu
    times = paired_batches(plain, 20 if args.quick else 80, rng)
    bare_s = np.array(times["bare"])
    ratios = np.array(times["ours"]) / bare_s
    one_by_one = float(np.median(np.array(times["one_by_one"]) / bare_s))
    bare = BATCH / float(np.median(bare_s))
    results["render_ratio_vs_bare"] = float(np.median(ratios))
    results["scaling_w2_over_w1"] = results["samples_per_s_w2"] / results["samples_per_s_w1"]
    where = f"{os.cpu_count()}-core machine, batch {BATCH}, one {SIZE}x{SIZE} camera"
    bar_chart(
        "loader_speed",
        f"DataLoader samples/s by pipeline and num_workers ({where})",
        list(chart.items()),
        "/s",
        "Regenerate with python benchmarks/loader_speed.py",
    )
    per_batch = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    bar_chart(
        "loader_vs_bare",
        f"Milliseconds per batch, the same items side by side, 0 workers (median of {len(bare_s)} batches)",
        [
            (
                "rendering the batch's frames",
                [
                    ("bare mujoco.Renderer", per_batch["bare"]),
                    ("DataLoader over the dataset", per_batch["ours"]),
                    ("dataset[i] one by one", per_batch["one_by_one"]),
                ],
            )
        ],
        "ms",
        f"{where}; regenerate with python benchmarks/loader_speed.py",
    )
    costs = transform_costs(plain, 5 if args.quick else 30)
    body = (
        f"stack_three, 10 expert demos, one camera (agentview) rendered at {SIZE}x{SIZE} per item, action "
        f"chunk 10, batch {BATCH}, random items; {batches} batches timed after 1 + 2 per worker of "
        f"warm-up, median of {REPEATS} runs. "
        "Machine: 2 cores, so 2 workers compete with the main process. Bare: `mujoco.Renderer` on the same "
        "model and states in "
        f"this process, rendering the same items' frames: {bare:,.0f} fps (median over {len(bare_s)} "
        "batches, each timed side by side with a 0-worker DataLoader batch of ours on those items).\n\n"
        + "![samples/s by pipeline and workers](../images/loader_speed.png)\n\n"
        + table(
            [
                "pipeline",
                "workers",
                "samples / s",
                "per worker",
                "RSS / USS per worker (MB)",
                "main process CPU",
            ],
            rows,
        )
        + "\n\nOur time per batch / bare rendering's on the same items (0 workers; median of the batches' "
        f"ratios): {results['render_ratio_vs_bare']:.2f} (quartiles {np.percentile(ratios, 25):.2f}-"
        f"{np.percentile(ratios, 75):.2f}); the same items made one by one (`ds[i]`, then "
        f"`default_collate`): {one_by_one:.2f}; "
        "2 workers / 1 worker: "
        f"{results['scaling_w2_over_w1']:.2f}, while the main process, receiving the batches, used "
        f"{100 * main_cpu_of[2]:.0f} % of a core of the 2 the workers run on. "
        "Targets: >= 300 samples/s per worker, within 1.3x of bare "
        "rendering, near-linear in workers.\n\n"
        "![time per batch against bare rendering](../images/loader_vs_bare.png)\n\n"
        "Sample-stage transforms, per item (the same items, one frame of one camera, one process and one "
        "torch thread, as in a worker; an item "
        f"of the on-the-fly pipeline above takes ~{1e6 / results['samples_per_s_w0']:,.0f} µs):\n\n"
        + table(["transform", "µs per item"], costs)
        + "\n\nThe batched kornia versions (`rocoda_torch.transforms.batched`) apply the same transforms "
        "after collation, on a GPU where there is one."
    )
    report("loader_speed", "Dataset throughput", body, results, args.quick)


if __name__ == "__main__":
    main()
