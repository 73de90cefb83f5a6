"""The Ray backend on a real local Ray instance (one for the whole module: starting one costs seconds):
SE3Retarget and CausalResample give the same arrays as this process and a local pool, a rerun loads its
shards instead of running them, a lost worker's shard is retried, and `rocoda augment --ray` works."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

if os.environ.get("ROCODA_REQUIRE_RAY") == "1":  # `make test`: the distributed extra is part of setup
    import ray
else:
    ray = pytest.importorskip("ray", reason="the distributed extra (ray) is not installed")

from rocoda_torch.backends import LocalPool, RayBackend, Serial
from rocoda_torch.cli import main
from rocoda_torch.datasets import AugmentedDemoDataset
from rocoda_torch.io.robomimic import write_robomimic
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample, SE3Retarget


@pytest.fixture(scope="module")
def local_ray():
    import sys

    # Ray's workers cannot import this test module: send its functions by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def demos():
    episodes, _ = collect_expert_demos("pick_place", 3, seed=0, cameras=())
    return episodes


def arrays(episodes) -> list[tuple[str, np.ndarray, np.ndarray]]:
    return [(e.name, np.asarray(e.states), np.asarray(e.actions)) for e in episodes]


def same(a, b) -> bool:
    return len(a) == len(b) and all(
        x[0] == y[0] and np.array_equal(x[1], y[1]) and np.array_equal(x[2], y[2])
        for x, y in zip(a, b, strict=True)
    )


def test_without_ray_the_backend_and_the_option_say_how_to_get_it(tmp_path):
    import subprocess
    import sys

    script = (
        "import sys; sys.modules['ray'] = None\n"  # as if the distributed extra were not installed
        "from rocoda_torch.backends import RayBackend, Serial\n"
        "from rocoda_torch.cli import main\n"
        "try:\n"
        "    RayBackend().run_jobs((print, ()), abs, [1], key='k')\n"
        "except ImportError as exc:\n"
        "    print('IMPORT', exc)\n"
        f"print('STATUS', main(['augment', 'x.hdf5', '--out', {str(tmp_path / 'o.hdf5')!r}, '--ray']))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert "IMPORT the Ray backend needs Ray: pip install 'rocoda-torch[distributed]'" in out.stdout
    assert "STATUS 2" in out.stdout
    assert out.stderr.strip().splitlines()[-1] == (
        "rocoda: error: --ray needs Ray: pip install 'rocoda-torch[distributed]' (or pip install ray)"
    )


def test_se3_on_ray_equals_this_process_and_a_local_pool(local_ray, demos, tmp_path):
    t = SE3Retarget(5)
    serial, rs = t.generate(demos, seed=3, backend=Serial())
    pooled, rp = t.generate(demos, seed=3, backend=LocalPool(2))
    backend = RayBackend(shard_size=2, shard_dir=tmp_path)
    on_ray, rr = t.generate(demos, seed=3, backend=backend)
    assert same(arrays(serial), arrays(pooled)) and same(arrays(serial), arrays(on_ray))
    assert rs == rp == rr and len(on_ray) == 5
    assert backend.stats["shards_run"] >= 3 and backend.stats["shards_loaded"] == 0
    # A rerun (an interrupted driver started again) loads the shards instead of running them.
    again = RayBackend(shard_size=2, shard_dir=tmp_path)
    rerun, _ = t.generate(demos, seed=3, backend=again)
    assert same(arrays(rerun), arrays(on_ray))
    # (shards past the fifth success were run ahead but are not needed again)
    assert again.stats["shards_run"] == 0 and 1 <= again.stats["shards_loaded"] <= backend.stats["shards_run"]


def test_causal_resample_on_ray_equals_this_process(local_ray, demos, tmp_path):
    t = CausalResample(num_per_episode=2)
    serial, s1 = t.generate(demos, seed=1)
    on_ray, s2 = CausalResample(num_per_episode=2).generate(
        demos, seed=1, backend=RayBackend(shard_size=1, shard_dir=tmp_path)
    )
    assert same(arrays(serial), arrays(on_ray)) and len(on_ray) == 6
    assert s1.draws == s2.draws and s1.accepted == s2.accepted


def _nothing() -> None:
    pass


def _dies_once(job: tuple[int, str]) -> int:
    """Kills its worker process the first time job 3 runs (a lost worker), then succeeds."""
    j, marker = job
    if j == 3 and not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)
    return j * j


def test_a_lost_worker_is_retried_and_the_result_is_complete(local_ray, tmp_path):
    marker = str(tmp_path / "died")
    backend = RayBackend(shard_size=2, shard_dir=tmp_path / "shards", max_retries=2)
    out = backend.run_jobs((_nothing, ()), _dies_once, [(j, marker) for j in range(8)], key="lost-worker")
    assert os.path.exists(marker)  # the worker did die
    assert out == [j * j for j in range(8)]


def test_rocoda_augment_with_ray_writes_the_same_demos_as_without(local_ray, demos, tmp_path, capsys):
    src = tmp_path / "src.hdf5"
    write_robomimic(demos, src)
    os.environ["ROCODA_CACHE"] = str(tmp_path / "cache")  # the default shard folder
    try:
        assert (
            main(["augment", str(src), "--out", str(tmp_path / "ray.hdf5"), "--se3", "3", "--ray", "--quiet"])
            == 0
        )
        assert (
            main(["augment", str(src), "--out", str(tmp_path / "local.hdf5"), "--se3", "3", "--quiet"]) == 0
        )
    finally:
        del os.environ["ROCODA_CACHE"]
    capsys.readouterr()
    with h5py.File(tmp_path / "ray.hdf5") as a, h5py.File(tmp_path / "local.hdf5") as b:
        assert sorted(a["data"]) == sorted(b["data"]) and len(a["data"]) == 3
        for d in a["data"]:
            assert np.array_equal(a[f"data/{d}/states"][()], b[f"data/{d}/states"][()])
            assert np.array_equal(a[f"data/{d}/actions"][()], b[f"data/{d}/actions"][()])


def test_a_frame_cache_rendered_on_ray_equals_one_rendered_here(local_ray, demos, tmp_path):
    kwargs = {"cameras": ["agentview"], "image_size": 32, "frame_cache": True, "progress": False}
    here = AugmentedDemoDataset(demos, [], cache_dir=tmp_path / "here", **kwargs)
    shards = tmp_path / "shards"
    backend = RayBackend(shard_size=1, shard_dir=shards)
    on_ray = AugmentedDemoDataset(demos, [], cache_dir=tmp_path / "ray", build_backend=backend, **kwargs)
    assert backend.stats["shards_run"] == len(demos)  # one episode a chunk here: every one went to Ray
    with h5py.File(here.frame_paths["agentview"]) as a, h5py.File(on_ray.frame_paths["agentview"]) as b:
        assert np.array_equal(a["frames/agentview"][()], b["frames/agentview"][()])
    assert not shards.exists() or not any(shards.iterdir())  # the shards' copy of the frames is gone
