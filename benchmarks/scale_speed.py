"""SE3Retarget trials per second on this machine with the local process pool and with Ray at 1 and 2
workers, and Ray's overhead per shard (a run of empty jobs). The same trials in every setting: the outputs
are checked equal, so the comparison is of the engines alone."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import tempfile
import time

import numpy as np
from _report import report, table

from rocoda_torch.backends import LocalPool, RayBackend, Serial
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import SE3Retarget


def _noop_init() -> None:
    pass


def _noop(job: int) -> int:
    return job


def timed(transform, demos, backend) -> tuple[float, list]:
    start = time.perf_counter()
    out, _ = transform.generate(demos, seed=0, backend=backend)
    return time.perf_counter() - start, [(np.asarray(e.states), np.asarray(e.actions)) for e in out]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--attempts", type=int, default=None)
    parser.add_argument("--shard-size", type=int, default=4)
    args = parser.parse_args()
    import ray

    attempts = args.attempts or (12 if args.quick else 200)
    demos, _ = collect_expert_demos("stack_three", 10, seed=0, cameras=())
    transform = SE3Retarget(attempts, mode="attempts")
    rows, results, reference = [], {}, None
    serial_s, reference = timed(transform, demos, Serial())
    rows.append(["this process", 1, f"{attempts / serial_s:.2f}", "-"])
    speeds = {}
    for workers in (1, 2):
        pool_s, out = timed(transform, demos, LocalPool(workers))
        assert all(np.array_equal(a[0], b[0]) for a, b in zip(out, reference, strict=True))
        speeds[("pool", workers)] = attempts / pool_s
        rows.append(["local pool", workers, f"{attempts / pool_s:.2f}", "-"])
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        try:
            with tempfile.TemporaryDirectory() as shards:
                backend = RayBackend(shard_size=args.shard_size, shard_dir=shards)
                ray_s, out = timed(transform, demos, backend)
                assert all(np.array_equal(a[0], b[0]) for a, b in zip(out, reference, strict=True))
                empty = RayBackend(shard_size=1, shard_dir=shards)
                n = 40
                start = time.perf_counter()
                empty.run_jobs((_noop_init, ()), _noop, list(range(n)), key=f"noop-{workers}")
                per_shard = (time.perf_counter() - start) / n
        finally:
            ray.shutdown()
        speeds[("ray", workers)] = attempts / ray_s
        rows.append(["Ray (local instance)", workers, f"{attempts / ray_s:.2f}", f"{1000 * per_shard:.1f}"])
    body = (
        f"stack_three, {attempts} SE3Retarget attempts from 10 expert demos, no rendering, each engine "
        "started afresh (its start-up, a few seconds a worker to import torch and build the scene, is in "
        "the time); shards of "
        f"{args.shard_size} trials. The outputs of every row are checked equal to this process's.\n\n"
        + table(["engine", "workers", "trials/s", "Ray overhead per shard (ms, empty jobs)"], rows)
    )
    results["ray_trials_per_s"] = speeds[("ray", 2)]
    results["ray_vs_pool_ratio"] = speeds[("ray", 2)] / speeds[("pool", 2)]
    report("scale_speed", "Scale-out: local pool vs Ray", body, results, args.quick)


if __name__ == "__main__":
    main()
