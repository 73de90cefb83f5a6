"""Where the episode stages run their jobs: in this process, a local process pool, or a Ray cluster.

A stage hands `run_jobs` an initialiser (a module-level function and its arguments: each worker process
builds its own simulator once), a job function, and the jobs in order; it gets the results back in job
order whatever ran them, so a stage's output depends on its seed alone, never on the backend or the
number of workers. `stop(prefix)` ends an open-ended run (SE3Retarget stops once the results in order hold
enough successes); jobs past the stopping point may have run and are dropped.

`RayBackend` groups the jobs into shards of `shard_size` jobs, one Ray task per shard (Ray retries a task
whose worker or node was lost). Each finished shard is written to its own file under a fixed name in
`shard_dir/<run key>/` by the driver: a rerun after an interrupted driver loads the shards that exist
instead of running them again, and a retried task can only overwrite, never duplicate, its shard.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from .paths import default_cache_root

Init = tuple[Callable[..., None], tuple]


class Backend:
    """Runs jobs; see the module docstring."""

    def run_jobs(
        self,
        init: Init,
        work: Callable[[Any], Any],
        jobs: Sequence[Any],
        *,
        key: str,
        stop: Callable[[list[Any]], bool] | None = None,
        progress: Callable[[Any], None] | None = None,
        release: Callable[[], None] | None = None,
    ) -> list[Any]:
        """`release()`, if given, undoes `init` in a process that outlives the run (this one, for
        `Serial`): the stage's worker holds a simulator and renderer, which must not pile up."""
        raise NotImplementedError  # an interface: Serial, LocalPool and RayBackend implement it

    def describe(self) -> str:
        return type(self).__name__


@dataclass
class Serial(Backend):
    """Every job in this process, one after the other."""

    def run_jobs(self, init, work, jobs, *, key, stop=None, progress=None, release=None):
        fn, args = init
        fn(*args)
        out: list[Any] = []
        try:
            for job in jobs:
                if stop is not None and stop(out):
                    break
                out.append(work(job))
                if progress:
                    progress(out[-1])
        finally:
            if release is not None:
                release()
        return out


@dataclass
class LocalPool(Backend):
    """`workers` spawned processes on this machine; jobs go out in batches of `batch_per_worker` each."""

    workers: int = 2
    batch_per_worker: int = 4

    def run_jobs(self, init, work, jobs, *, key, stop=None, progress=None, release=None):
        out: list[Any] = []
        # The initialiser's arguments (the source episodes: megabytes) go to the workers through a file.
        # Passed as initargs, they are written down each worker's start-up pipe, and a worker that dies
        # before reading them all leaves this process blocked on that write for ever, no error raised.
        _sweep_stale_pool_folders(Path(tempfile.gettempdir()))
        with tempfile.TemporaryDirectory(prefix=f"{POOL_FOLDER_PREFIX}{os.getpid()}-") as folder:
            init_file = Path(folder) / "init.pkl"
            with open(init_file, "wb") as f:
                pickle.dump(init, f, protocol=pickle.HIGHEST_PROTOCOL)
            try:
                with ProcessPoolExecutor(
                    self.workers,
                    mp_context=get_context("spawn"),
                    initializer=_pool_worker_init,
                    initargs=(os.getpid(), str(init_file)),
                ) as pool:
                    batch = self.batch_per_worker * self.workers if stop is not None else max(1, len(jobs))
                    for start in range(0, len(jobs), batch):
                        if stop is not None and stop(out):
                            break
                        for result in pool.map(work, jobs[start : start + batch], chunksize=1):
                            out.append(result)
                            if progress:
                                progress(result)
            except BrokenProcessPool as exc:
                raise RuntimeError(
                    f"rocoda: a worker of the local pool of {self.workers} processes died ({exc}): it was "
                    f"killed, or it failed as it started and what it printed above says why"
                ) from exc
        return out

    def describe(self) -> str:
        return f"local pool of {self.workers} processes"


# A pool's init file lives in `<temp>/rocoda-pool-<pid of the pool's process>-<random>/`.
POOL_FOLDER_PREFIX = "rocoda-pool-"
# A folder is swept only once it is this old: a pool in another PID namespace sharing the temp folder may
# look dead from here, and its workers read the file within seconds of the pool's start.
STALE_POOL_FOLDER_S = 600.0


def _sweep_stale_pool_folders(root: Path) -> None:
    """Removes the init folders of pools whose process is gone. A pool killed with SIGKILL cannot remove
    its own, and each holds a pickled copy of the source episodes (megabytes)."""
    now = time.time()
    for folder in root.glob(f"{POOL_FOLDER_PREFIX}*-*"):
        pid = folder.name[len(POOL_FOLDER_PREFIX) :].split("-", 1)[0]
        if not pid.isdigit() or _process_exists(int(pid)):
            continue
        try:
            if now - folder.stat().st_mtime < STALE_POOL_FOLDER_S:
                continue
        except FileNotFoundError:
            continue  # another pool swept it first
        shutil.rmtree(folder, ignore_errors=True)


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


# How often a pool worker checks that the process that started it is alive.
PARENT_CHECK_S = 0.5


def _pool_worker_init(parent: int, init_file: str) -> None:
    """A pool worker's start: a watch on its parent, then the stage's initialiser. A spawned worker holds
    both ends of the pool's job queue, so when the parent is killed (SIGKILL, the OOM killer) it waits on
    that queue forever, a simulator and renderer held; the watch ends it once it has been orphaned."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_S)
        os._exit(1)

    threading.Thread(target=watch, name="rocoda-parent-watch", daemon=True).start()
    with open(init_file, "rb") as f:
        fn, args = pickle.load(f)  # written by this worker's parent, a moment ago
    fn(*args)


def backend_for(num_workers: int, backend: Backend | None = None) -> Backend:
    """The backend a stage uses: the one given, else a pool of `num_workers` (> 1), else this process."""
    if backend is not None:
        return backend
    return LocalPool(num_workers) if num_workers and num_workers > 1 else Serial()


def run_key(*parts: Any) -> str:
    """A digest of what makes a run's jobs what they are (the stage's config, seed, source fingerprint)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:20]


# ---- Ray -----------------------------------------------------------------------------------------------

RAY_MISSING = (
    "the Ray backend needs Ray: pip install 'rocoda-torch[distributed]' (or pip install ray), "
    "then start a cluster with `ray start --head` or let rocoda start a local one"
)


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ImportError(RAY_MISSING) from None
    return ray


# Per Ray worker process: the initialised stage workers, by the key of the run that made them (Ray
# reuses worker processes across tasks: a shard of a run already seen skips building its simulator).
_ready: dict[str, bool] = {}


def _shard_task(key: str, init: Init, work: Callable, jobs: list) -> list:
    os.environ.setdefault("MUJOCO_GL", "egl")
    if key not in _ready:
        fn, args = init
        fn(*args)
        _ready.clear()  # one run's worker per process: the stage modules hold a single global worker
        _ready[key] = True
    return [work(job) for job in jobs]


@dataclass
class RayBackend(Backend):
    """Shards on a Ray cluster: `address` of a running one ("auto", "ray://host:10001", ...) or None to
    use the instance this process already initialised, else start a local one (with `num_cpus`)."""

    address: str | None = None
    shard_size: int = 8
    max_in_flight: int | None = None  # shards submitted ahead (default: twice the cluster's CPUs)
    shard_dir: str | os.PathLike | None = None
    num_cpus: int | None = None
    max_retries: int = 3
    stats: dict[str, Any] = field(default_factory=dict, compare=False)

    def _ray(self):
        ray = _import_ray()
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if self.address:
                kwargs["address"] = self.address
            elif self.num_cpus:
                kwargs["num_cpus"] = self.num_cpus
            ray.init(**kwargs)
        return ray

    def _dir(self, key: str) -> Path:
        root = Path(self.shard_dir) if self.shard_dir is not None else default_cache_root() / "shards"
        return root / key

    def run_jobs(self, init, work, jobs, *, key, stop=None, progress=None, release=None):
        ray = self._ray()
        folder = self._dir(key)
        folder.mkdir(parents=True, exist_ok=True)
        shards = [list(jobs[i : i + self.shard_size]) for i in range(0, len(jobs), self.shard_size)]
        in_flight_max = self.max_in_flight or max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(max_retries=self.max_retries)(_shard_task)
        init_ref = ray.put(init)
        done: dict[int, list] = {}
        pending: dict[Any, int] = {}
        loaded = submitted = 0
        next_shard = 0

        def prefix() -> list:
            out: list[Any] = []
            for i in range(len(shards)):
                if i not in done:
                    break
                out.extend(done[i])
            return out

        while True:
            finished = stop is not None and stop(prefix())
            while not finished and next_shard < len(shards) and len(pending) < in_flight_max:
                path = folder / f"shard_{next_shard:06d}.pkl"
                saved = _read_shard(path, shards[next_shard])
                if saved is not None:
                    done[next_shard] = saved
                    loaded += 1
                    for r in saved:
                        if progress:
                            progress(r)
                else:
                    pending[remote.remote(key, init_ref, work, shards[next_shard])] = next_shard
                    submitted += 1
                next_shard += 1
                finished = stop is not None and stop(prefix())
            if not pending:
                if finished or next_shard >= len(shards):
                    break
                continue
            ready, _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(ready[0])
            results = ray.get(ready[0])
            _write_shard(folder / f"shard_{index:06d}.pkl", shards[index], results)
            done[index] = results
            for r in results:
                if progress:
                    progress(r)
        for ref in pending:  # shards past the stopping point that are still running
            ray.cancel(ref, force=False)
        self.stats = {"shards_run": submitted, "shards_loaded": loaded, "shard_dir": str(folder)}
        return prefix()

    def describe(self) -> str:
        return f"Ray ({self.address or 'local'}), shards of {self.shard_size}"


def _write_shard(path: Path, jobs: list, results: list) -> None:
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    with open(tmp, "wb") as f:
        pickle.dump({"jobs": jobs, "results": results}, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


def _read_shard(path: Path, jobs: list) -> list | None:
    """A shard this run wrote before (its jobs must match: a different run never reuses it)."""
    if not path.is_file():
        return None
    with contextlib.suppress(Exception):  # a damaged shard is run again
        with open(path, "rb") as f:
            saved = pickle.load(f)  # our own file, written by the driver of this run key
        if saved["jobs"] == jobs:
            return saved["results"]
    return None


__all__ = ["Backend", "LocalPool", "RayBackend", "Serial", "backend_for", "ray_available", "run_key"]
