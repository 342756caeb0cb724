"""Batches from DataLoader workers through recycled shared-memory slots (policy.data.shared_batches): the same
tensors as in-process collation, slots reused only once every tensor and view of their batch is gone."""

from __future__ import annotations

import gc
import os

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from policy.data import shared_batches
from policy.data.collate import collate

pytestmark = pytest.mark.skipif(not hasattr(os, "memfd_create"), reason="shared batch slots need os.memfd_create")

BATCH = 4


class SyntheticSamples(Dataset):
    """Samples with the policy dataset's key layout; every value is a function of the index, cloud sizes vary."""

    def __init__(self, n: int, points=lambda i: 200 + 37 * (i % 5)):
        self.n, self.points = n, points

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        rng = np.random.default_rng(i)
        n = self.points(i)
        return {
            "cloud_coords": rng.integers(-300, 300, (n, 3)).astype(np.int32),
            "cloud_feats": rng.standard_normal((n, 6)).astype(np.float32),
            "tactile": rng.standard_normal((120, 12)).astype(np.float32),
            "action_is_pad": rng.random(8) > 0.5,
            "episode_index": np.int64(i // 10),
        }


def expected_batches(dataset, batch=BATCH):
    return [collate([dataset[i] for i in range(start, min(start + batch, len(dataset)))])
            for start in range(0, len(dataset), batch)]


def assert_same_batch(got: dict, want: dict):
    assert set(got) == set(want)
    assert got["batch_size"] == want["batch_size"]
    for key, value in want.items():
        if torch.is_tensor(value):
            assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
            assert torch.equal(got[key], value), key


def loader(dataset, **kw):
    return DataLoader(dataset, batch_size=BATCH, num_workers=1, collate_fn=collate, **kw)


def test_in_process_collate_gives_plain_tensors():
    batch = collate([SyntheticSamples(3)[i] for i in range(3)])
    assert isinstance(batch, dict) and batch["batch_size"] == 3
    coords = batch["cloud_coords"]
    assert coords.dtype == torch.int32 and coords.shape[1] == 4
    assert torch.equal(torch.unique(coords[:, 0]), torch.arange(3, dtype=torch.int32))
    assert batch["episode_index"].dtype == torch.int64 and batch["action_is_pad"].dtype == torch.bool


def test_worker_batches_equal_in_process_batches_and_slots_are_reused():
    dataset = SyntheticSamples(64)
    want = expected_batches(dataset)
    shared_batches.received_slots.clear()
    got = 0
    for batch, expected in zip(loader(dataset), want):  # each batch dropped before the one after next arrives
        assert_same_batch(batch, expected)
        got += 1
    assert got == len(want) == 16
    received = list(shared_batches.received_slots)
    assert len(received) == got, "every batch should have come through a slot"
    assert len(set(received)) <= shared_batches.SLOTS_PER_WORKER < len(received)  # slots were reused


def test_batches_kept_by_the_consumer_are_never_overwritten():
    dataset = SyntheticSamples(48)
    want = expected_batches(dataset)
    shared_batches.received_slots.clear()
    kept = list(loader(dataset))  # every batch held: the pool runs out of slots, later batches go the usual way
    assert len(shared_batches.received_slots) <= shared_batches.SLOTS_PER_WORKER < len(kept)
    for batch, expected in zip(kept, want):
        assert_same_batch(batch, expected)


def test_a_view_holds_its_slot_until_it_is_gone():
    dataset = SyntheticSamples(80)
    want = expected_batches(dataset)
    shared_batches.received_slots.clear()
    it = iter(loader(dataset))
    first = next(it)
    view = first["cloud_feats"][:5].view(-1)  # a view of a tensor of the first batch, the batch itself dropped
    held = shared_batches.received_slots[0]
    del first
    gc.collect()
    for _ in range(8):
        next(it)
    assert held not in shared_batches.received_slots[1:], "a slot was reused while a view of its batch lived"
    assert torch.equal(view, want[0]["cloud_feats"][:5].view(-1))
    del view
    gc.collect()
    for _ in range(8):
        next(it)
    assert held in shared_batches.received_slots[9:], "the slot stayed held after its last view was gone"


def test_a_batch_larger_than_the_slots_gets_a_larger_pool():
    dataset = SyntheticSamples(24, points=lambda i: 5000 if i >= 16 else 100)  # batches 5 and 6 are 50x larger
    want = expected_batches(dataset)
    shared_batches.received_slots.clear()
    got = list(zip(loader(dataset), want))
    for batch, expected in got:
        assert_same_batch(batch, expected)
    tokens = [token for token, _ in shared_batches.received_slots]
    assert len(set(tokens)) == 2 and tokens[-1] != tokens[0]


def test_persistent_workers_keep_their_pool_across_epochs():
    dataset = SyntheticSamples(40)
    want = expected_batches(dataset)
    data = loader(dataset, persistent_workers=True)
    for _ in range(2):  # two epochs on the same worker and pool
        for batch, expected in zip(data, want):
            assert_same_batch(batch, expected)


def test_without_memfd_batches_go_the_usual_way(monkeypatch):
    def no_memfd(*args):
        raise OSError(38, "Function not implemented")

    monkeypatch.setattr(os, "memfd_create", no_memfd)  # the forked worker inherits the patched os module
    dataset = SyntheticSamples(16)
    want = expected_batches(dataset)
    shared_batches.received_slots.clear()
    got = list(loader(dataset))  # the worker warns (on its own stderr) and sends every batch the usual way
    assert shared_batches.received_slots == []
    for batch, expected in zip(got, want):
        assert_same_batch(batch, expected)
