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
from _report import report, table
from torch.utils.data import DataLoader, Dataset

from rocoda_torch.datasets import AugmentedDemoDataset
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample, ProprioNoise, ResizeCrop

SIZE = 84
BATCH = 32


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


def children_rss_mb() -> list[float]:
    me = os.getpid()
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            status = Path(f"/proc/{pid}/status").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        if int(fields.get("PPid", "0").strip()) == me and "VmRSS" in fields:
            out.append(int(fields["VmRSS"].split()[0]) / 1024)
    return out


def throughput(ds: Dataset, workers: int, batches: int) -> tuple[float, list[float]]:
    order = torch.Generator().manual_seed(0)
    loader = DataLoader(
        ds,
        batch_size=BATCH,
        shuffle=True,
        num_workers=workers,
        generator=order,
        persistent_workers=workers > 0,
    )
    it = iter(loader)
    next(it)  # warm up: workers start, build their scenes, fill the prefetch queue
    rss = children_rss_mb()
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    rate = batches * BATCH / (time.perf_counter() - start)
    del it, loader
    return rate, rss


def bare_renderer_fps(ds: AugmentedDemoDataset, frames: int) -> float:
    env = ds._scene_env()
    m, d = env.model, mujoco.MjData(env.model)
    r = mujoco.Renderer(m, SIZE, SIZE)
    states = np.concatenate([e.states for e in ds.episodes])
    nq = m.nq
    start = time.perf_counter()
    for s in states[:frames]:
        d.qpos[:] = s[1 : 1 + nq]
        d.qvel[:] = s[1 + nq :]
        mujoco.mj_forward(m, d)
        r.update_scene(d, camera="agentview")
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        r.render()
    fps = min(frames, len(states)) / (time.perf_counter() - start)
    r.close()
    return fps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    batches = 6 if args.quick else 30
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

    rows, results = [], {}
    for name, ds in (
        ("on-the-fly rendering", plain),
        ("+ online CausalResample, crop, noise", augmented),
        ("pre-rendered frames (HDF5)", pre),
    ):
        for workers in (0, 1, 2):
            rate, rss = throughput(ds, workers, batches)
            per_worker = f"{np.mean(rss):.0f}" if rss else "-"
            rows.append([name, workers, f"{rate:,.0f}", f"{rate / max(workers, 1):,.0f}", per_worker])
            if ds is plain:
                results[f"samples_per_s_w{workers}"] = rate
    # This machine's speed drifts from minute to minute: the ratio compares bare and ours measured in
    # alternation, median of five rounds each, rather than two numbers taken minutes apart.
    bares, ours = [], []
    for _ in range(5):
        bares.append(bare_renderer_fps(plain, 200 if args.quick else 600))
        ours.append(throughput(plain, 0, 3 if args.quick else 8)[0])
    bare = float(np.median(bares))
    results["render_ratio_vs_bare"] = bare / float(np.median(ours))
    body = (
        f"stack_three, 10 expert demos, one camera (agentview) rendered at {SIZE}x{SIZE} per item, action "
        f"chunk 10, batch {BATCH}, shuffled; {batches} batches timed after the first. Machine: 2 cores, so 2 "
        "workers compete with the main process. Bare: `mujoco.Renderer` on the same model and states in "
        f"this process: {bare:,.0f} fps (median of 5 rounds, alternating with 0-worker rounds of ours).\n\n"
        + table(["pipeline", "workers", "samples / s", "per worker", "RSS per worker (MB)"], rows)
        + "\n\nbare renderer fps / on-the-fly samples per s (0 workers, medians of the alternating rounds): "
        f"{results['render_ratio_vs_bare']:.2f}. Targets: >= 300 samples/s per worker, within 1.3x of bare "
        "rendering, near-linear in workers."
    )
    report("loader_speed", "Dataset throughput", body, results, args.quick)


if __name__ == "__main__":
    main()
