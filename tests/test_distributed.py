"""DistributedDataParallel: two real gloo ranks on the CPU, each with DataLoader workers, take the epoch's
items once each, and every item is the one a single process makes; set_epoch reaches persistent workers."""

from __future__ import annotations

import itertools
import json
import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.utils.data import DataLoader

from rocoda_torch.datasets import AugmentedDemoDataset, RankSampler
from rocoda_torch.io.robomimic import write_robomimic
from rocoda_torch.sim.record import collect_expert_demos
from rocoda_torch.transforms import CausalResample, ProprioNoise

SIZE = 24
EPOCHS = (0, 1)


def make_dataset(path, cache) -> AugmentedDemoDataset:
    return AugmentedDemoDataset(
        path,
        [CausalResample(mode="online"), ProprioNoise(0.01)],
        cameras=["agentview"],
        image_size=SIZE,
        obs_horizon=2,
        action_horizon=4,
        cache_dir=cache,
        progress=False,
    )


def fingerprints(batch) -> list[tuple[int, float]]:
    """(index, a number that changes with any pixel or observation of the item) per item."""
    images = batch["images"]["agentview"].double().flatten(1)
    weights = torch.arange(images.shape[1], dtype=torch.float64) % 97 + 1
    obs = batch["obs"]["robot0_eef_pos"].double().flatten(1).sum(1) + batch["obs"]["object"].double().flatten(
        1
    ).sum(1)
    values = (images * weights).sum(1) + 1e3 * obs
    return [(int(i), float(v)) for i, v in zip(batch["index"], values, strict=True)]


def _rank(rank: int, world: int, port: int, path: str, cache: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        ds = make_dataset(path, cache)
        sampler = RankSampler(ds, shuffle=True, seed=7, pad=False)  # rank and world from the process group
        loader = DataLoader(ds, batch_size=8, sampler=sampler, num_workers=2, persistent_workers=True)
        seen = {}
        for epoch in EPOCHS:
            sampler.set_epoch(epoch)
            seen[epoch] = [fp for batch in loader for fp in fingerprints(batch)]
        gathered = [None] * world
        dist.all_gather_object(gathered, seen)
        if rank == 0:
            with open(out, "w") as f:
                json.dump({"ranks": gathered, "length": len(ds)}, f)
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    demos, _ = collect_expert_demos("stack_three", 2, seed=0, cameras=())
    path = root / "source.hdf5"
    write_robomimic(demos, path)
    return path, root / "cache"


def test_two_gloo_ranks_take_each_item_once_and_match_a_single_process(source, tmp_path):
    path, cache = source
    ds = make_dataset(path, cache)  # builds the cache the ranks then share
    out = tmp_path / "ranks.json"
    mp.spawn(_rank, args=(2, _free_port(), str(path), str(cache), str(out)), nprocs=2, join=True)
    result = json.loads(out.read_text())
    assert result["length"] == len(ds)
    for epoch in EPOCHS:
        per_rank = [dict(r[str(epoch)]) for r in result["ranks"]]
        indices = [i for r in result["ranks"] for i, _ in r[str(epoch)]]
        assert sorted(indices) == list(range(len(ds)))  # the union is the epoch, once each
        # The same items as one process with no workers makes for this epoch.
        ds.set_epoch(epoch)
        reference = {}
        for batch in DataLoader(ds, batch_size=16, num_workers=0):
            reference.update(fingerprints(batch))
        for r in per_rank:
            for i, v in r.items():
                assert v == pytest.approx(reference[int(i)], rel=0, abs=1e-6)
    # Epochs draw differently: the orders and the augmentations both change.
    first = [i for i, _ in result["ranks"][0]["0"]]
    second = [i for i, _ in result["ranks"][0]["1"]]
    assert first != second


def test_set_epoch_reaches_persistent_workers(source):
    path, cache = source
    ds = make_dataset(path, cache)
    order = list(range(0, len(ds), 7))[:24]
    subset = torch.utils.data.Subset(ds, order)
    persistent = DataLoader(subset, batch_size=8, num_workers=2, persistent_workers=True)
    for epoch in EPOCHS:
        ds.set_epoch(epoch)
        got = [fp for b in persistent for fp in fingerprints(b)]
        want = [fp for b in DataLoader(subset, batch_size=8, num_workers=0) for fp in fingerprints(b)]
        assert got == want
    ds.set_epoch(0)
    zero = [fp for b in DataLoader(subset, batch_size=8) for fp in fingerprints(b)]
    assert zero != want  # epoch 1's draws differ from epoch 0's


def test_padded_ranks_get_equal_counts_and_unpadded_ones_partition():
    n = 11
    padded = [list(RankSampler(range(n), num_replicas=3, rank=r, seed=1)) for r in range(3)]
    assert [len(p) for p in padded] == [4, 4, 4] and set(itertools.chain(*padded)) == set(range(n))
    exact = [list(RankSampler(range(n), num_replicas=3, rank=r, seed=1, pad=False)) for r in range(3)]
    assert sorted(itertools.chain(*exact)) == list(range(n))
    with pytest.raises(ValueError, match=r"rank must be in \[0, 3\)"):
        RankSampler(range(n), num_replicas=3, rank=3)
