"""Faults a user meets: two builders of one dataset at once, a build killed with SIGKILL at random points,
a full disk. Each build runs in its own real process."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from rocoda_torch.io.robomimic import write_robomimic
from rocoda_torch.sim.record import collect_expert_demos

BUILD = textwrap.dedent(
    """
    import json, os, sys, time
    from pathlib import Path
    from rocoda_torch.datasets import AugmentedDemoDataset
    from rocoda_torch.transforms import CausalResample, SE3Retarget
    source, cache = sys.argv[1], sys.argv[2]
    if len(sys.argv) > 4:  # a start line: build only once every builder has imported
        barrier, n = Path(sys.argv[3]), int(sys.argv[4])
        (barrier / f"ready-{os.getpid()}").touch()
        deadline = time.monotonic() + 300
        while len(list(barrier.glob("ready-*"))) < n and time.monotonic() < deadline:
            time.sleep(0.01)
    ds = AugmentedDemoDataset(source, [SE3Retarget(3), CausalResample(num_per_episode=1)], cameras=[],
                              cache_dir=cache, progress=False)
    print(json.dumps({**ds.build_log, "episodes": len(ds.episodes), "dir": str(ds.cache.dir)}), flush=True)
    """
)


def build_command(source: Path, cache: Path, start_line: tuple[Path, int] | None = None) -> list[str]:
    extra = [str(start_line[0]), str(start_line[1])] if start_line else []
    return [sys.executable, "-c", BUILD, str(source), str(cache), *extra]


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    demos, _ = collect_expert_demos("pick_place", 2, seed=0, cameras=())
    path = tmp_path_factory.mktemp("faults") / "source.hdf5"
    write_robomimic(demos, path)
    return path


@pytest.fixture(scope="module")
def reference(source, tmp_path_factory):
    """An uninterrupted build: its final stage's arrays and how long it took."""
    cache = tmp_path_factory.mktemp("reference")
    start = time.perf_counter()
    out = subprocess.run(build_command(source, cache), capture_output=True, text=True, check=True)
    seconds = time.perf_counter() - start
    log = json.loads(out.stdout)
    return final_arrays(Path(log["dir"])), seconds, log


def final_arrays(folder: Path) -> dict[str, np.ndarray]:
    with h5py.File(folder / "stage_1.hdf5", "r") as f:
        return {f"{d}/{k}": f[f"data/{d}/{k}"][()] for d in f["data"] for k in ("states", "actions")}


def test_two_concurrent_builders_do_the_work_once_and_agree(source, reference, tmp_path):
    # Both start building together (a start line after their imports): on a loaded machine one process's
    # imports can outlast the other's whole build, and then nothing runs concurrently.
    start_line = tmp_path / "start_line"
    start_line.mkdir()
    cache = tmp_path / "cache"
    procs = [
        subprocess.Popen(
            build_command(source, cache, (start_line, 2)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    logs = [json.loads(o[0]) for o in outs]
    assert sorted(len(log["built_stages"]) for log in logs) == [0, 2]  # one built both stages, one loaded
    assert logs[0]["episodes"] == logs[1]["episodes"] == reference[2]["episodes"]
    waiter = next(log for log in logs if not log["built_stages"])
    assert waiter["waited_s"] > 0
    got = final_arrays(Path(logs[0]["dir"]))
    assert got.keys() == reference[0].keys() and all(np.array_equal(got[k], reference[0][k]) for k in got)


def test_a_build_killed_at_random_points_resumes_to_the_same_cache(source, reference, tmp_path):
    want, seconds, _ = reference
    rng = np.random.default_rng(0)
    cache = tmp_path / "cache"
    killed_before_end = 0
    for delay in sorted(rng.uniform(0.3, 1.0, size=4) * seconds):
        proc = subprocess.Popen(
            build_command(source, cache), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        time.sleep(delay)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            killed_before_end += 1
        proc.wait()
        folders = [p for p in cache.glob("*") if p.is_dir()]
        for folder in folders:  # never a finished-looking cache without its stages
            if (folder / "manifest.json").exists():
                # The two-stage cache, or the shorter pipeline's one-stage cache it makes whole on the way.
                stages = len(json.loads((folder / "manifest.json").read_text())["stages"])
                assert stages in (1, 2)
                assert all((folder / f"stage_{i}.json").exists() for i in range(stages)), folder
    assert killed_before_end >= 2
    out = subprocess.run(build_command(source, cache), capture_output=True, text=True, check=True)
    got = final_arrays(Path(json.loads(out.stdout)["dir"]))
    assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in got)


def _user_namespaces() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.skipif(not _user_namespaces(), reason="needs unshare -rm to mount a small tmpfs without root")
def test_a_full_disk_fails_with_one_clear_message_and_no_complete_looking_cache(source, tmp_path):
    mount = tmp_path / "small"
    mount.mkdir()
    report = tmp_path / "after.json"
    # In a private mount namespace: a 200 kB tmpfs as the cache; after the build, list what it left there.
    listing = (
        "import json, os, sys; "
        "files = [os.path.join(r, f) for r, _, fs in os.walk(sys.argv[2]) for f in fs]; "
        "json.dump({'status': int(sys.argv[1]), 'files': files}, open(sys.argv[3], 'w'))"
    )
    script = (
        f"mount -t tmpfs -o size=200k tmpfs {shlex.quote(str(mount))} && "
        f"{shlex.join(build_command(source, mount))}; status=$?; "
        f"{shlex.join([sys.executable, '-c', listing])} $status "
        f"{shlex.quote(str(mount))} {shlex.quote(str(report))}"
    )
    out = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=600)
    after = json.loads(report.read_text())
    assert after["status"] != 0
    last = out.stderr.strip().splitlines()[-1]
    assert "no space left on the device while writing stage 0" in last and str(mount) in last
    assert not any(f.endswith("manifest.json") for f in after["files"])
    assert not any(".partial" in f for f in after["files"])  # no half-written file left behind
    assert not any(f.endswith(".hdf5") for f in after["files"])


POOL_SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from rocoda_torch.backends import LocalPool

    def init(folder):
        Path(folder, str(os.getpid())).write_text("")

    def work(job):
        time.sleep(120)
        return job

    if __name__ == "__main__":
        LocalPool(workers=2).run_jobs((init, (sys.argv[1],)), work, [0, 1], key="orphans")
    """
)

QUICK_POOL_SCRIPT = textwrap.dedent(
    """
    from rocoda_torch.backends import LocalPool

    def init():
        pass

    def work(job):
        return job * 2

    if __name__ == "__main__":
        assert LocalPool(workers=2).run_jobs((init, ()), work, [0, 1, 2], key="quick") == [0, 2, 4]
    """
)


def _alive(pid: int) -> bool:
    """Running, as opposed to gone or a zombie nobody reaped yet."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status


def test_a_killed_driver_leaves_no_pool_worker_behind_and_the_next_pool_sweeps_its_files(tmp_path):
    """SIGKILL the process that runs a local pool mid-job: its spawned workers (each holding a simulator
    in real runs) must not live on as orphans, and the next pool removes the init folder it left."""
    script = tmp_path / "pool_driver.py"
    script.write_text(POOL_SCRIPT)
    folder = tmp_path / "pids"
    folder.mkdir()
    temp = tmp_path / "temp"
    temp.mkdir()
    env = {**os.environ, "TMPDIR": str(temp)}
    driver = subprocess.Popen([sys.executable, str(script), str(folder)], env=env)
    try:
        deadline = time.monotonic() + 120
        while len(list(folder.iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        workers = [int(p.name) for p in folder.iterdir()]
        assert len(workers) == 2 and all(_alive(w) for w in workers)
    finally:
        driver.send_signal(signal.SIGKILL)
        driver.wait()
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [w for w in workers if _alive(w)]
    for w in left:  # do not leave them running if the check fails
        subprocess.run(["kill", "-9", str(w)], check=False)
    assert left == [], f"pool workers {left} outlived their killed driver"

    # SIGKILL let the driver remove nothing: its init folder (a pickled copy of the init payload) is left.
    leftover = list(temp.glob(f"rocoda-pool-{driver.pid}-*"))
    assert len(leftover) == 1 and (leftover[0] / "init.pkl").is_file()
    # A folder of a process that is still alive (this one) and a recent one of a dead process stay.
    live = temp / f"rocoda-pool-{os.getpid()}-live"
    recent = temp / f"rocoda-pool-{driver.pid}-recent"
    live.mkdir()
    recent.mkdir()
    an_hour_ago = time.time() - 3600
    for old in (leftover[0], live):
        os.utime(old, (an_hour_ago, an_hour_ago))
    quick = tmp_path / "quick_pool.py"
    quick.write_text(QUICK_POOL_SCRIPT)
    subprocess.run([sys.executable, str(quick)], env=env, check=True, timeout=120)
    assert sorted(p.name for p in temp.iterdir()) == sorted([live.name, recent.name])


UNGUARDED = textwrap.dedent(
    """
    # A user's script with no `if __name__ == "__main__":`: each spawned build worker runs it again.
    import sys
    from rocoda_torch.datasets import AugmentedDemoDataset
    from rocoda_torch.transforms import SE3Retarget
    AugmentedDemoDataset(sys.argv[1], [SE3Retarget(4)], cameras=[], cache_dir=sys.argv[2],
                         num_build_workers=2, progress=False)
    print("built")
    """
)


def test_a_script_without_a_main_guard_fails_with_the_fix_instead_of_hanging(source, tmp_path):
    # Before, each worker waited for the build lock its parent held while the parent waited for the
    # workers: the run hung with nothing on screen but "waiting for process <parent>".
    script = tmp_path / "unguarded.py"
    script.write_text(UNGUARDED)
    try:
        out = subprocess.run(
            [sys.executable, str(script), str(source), str(tmp_path / "cache")],
            capture_output=True,
            text=True,
            timeout=240,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("a build from a script without a main guard hung")
    assert out.returncode != 0 and "built" not in out.stdout
    assert 'Put the script\'s code under `if __name__ == "__main__":`' in out.stderr
    assert not list((tmp_path / "cache").glob("*/stage_0.json"))  # nothing that looks complete
