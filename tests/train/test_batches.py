import numpy as np
import torch

from icwm.train.batches import (
    ActionTokenCollate,
    SeededItems,
    StepBatchSampler,
    global_batch,
    pad_token_ids,
)
from support.train_toys import ToyTokenizer


def test_stream_visits_every_index_once_per_epoch():
    n, b = 23, 5
    stream = np.concatenate([global_batch(s, n, b, seed=3)[0] for s in range(2 * n)])
    # 2n steps of b = 2b epochs of n; each epoch is a permutation.
    for e in range(2 * b):
        assert sorted(stream[e * n : (e + 1) * n]) == list(range(n))
    assert not np.array_equal(stream[:n], stream[n : 2 * n])  # reshuffled each epoch


def test_batches_depend_only_on_seed_and_step():
    a, ea = global_batch(7, 10, 4, seed=1)
    b, eb = global_batch(7, 10, 4, seed=1)
    c, _ = global_batch(7, 10, 4, seed=2)
    assert np.array_equal(a, b) and np.array_equal(ea, eb) and not np.array_equal(a, c)
    assert list(ea) == [2, 2, 3, 3]  # positions 28..31 of 10-sample epochs
    _, straddle = global_batch(2, 10, 4, seed=1)  # positions 8..11
    assert list(straddle) == [0, 0, 1, 1]


def test_resumed_sampler_continues_the_stream_and_ranks_split_it():
    full = list(StepBatchSampler(17, 6, seed=0, start_step=0, total_steps=8))
    assert list(StepBatchSampler(17, 6, seed=0, start_step=5, total_steps=8)) == full[5:]
    shards = [list(StepBatchSampler(17, 6, 0, 0, 8, rank=r, world_size=3)) for r in range(3)]
    for step in range(8):
        merged = sorted(k for r in range(3) for k in shards[r][step])
        assert merged == sorted(full[step]) and all(len(s[step]) == 2 for s in shards)


def test_sampler_rejects_indivisible_batch():
    import pytest

    with pytest.raises(ValueError, match="divisible"):
        StepBatchSampler(10, 5, 0, 0, 1, rank=0, world_size=2)
    with pytest.raises(ValueError, match="empty"):
        StepBatchSampler(0, 4, 0, 0, 1)


class EpochRandomDataset(torch.utils.data.Dataset):
    """Like DemoDataset: randomness from (epoch, index) via set_epoch; also global numpy."""

    def __init__(self):
        self.epoch = 0

    def set_epoch(self, epoch):
        self.epoch = epoch

    def __len__(self):
        return 4

    def __getitem__(self, i):
        own = np.random.default_rng([self.epoch, i]).normal()
        return {"own": own, "global": np.random.normal()}  # noqa: NPY002


def test_seeded_items_repeat_and_leave_caller_rng_alone():
    items = SeededItems(EpochRandomDataset())
    np.random.seed(0)  # noqa: NPY002
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    a, b = items[(1, 123, 0)], items[(1, 123, 0)]
    assert a == b
    assert items[(1, 124, 0)]["global"] != a["global"]
    assert items[(1, 123, 1)]["own"] != a["own"]  # another epoch, other context draw
    assert np.array_equal(np.random.get_state()[1], before)  # noqa: NPY002


def test_a_batch_of_seeded_items_is_its_items_one_by_one_and_leaves_caller_rng_alone():
    """__getitems__ (what the DataLoader calls for a batch) keeps the RNG states once per
    batch: each item is what self[key] gives, and the caller's states come back."""
    import random

    items = SeededItems(EpochRandomDataset())
    keys = [(1, 123, 0), (2, 7, 0), (1, 123, 1), (3, 9, 2)]
    np.random.seed(0)  # noqa: NPY002
    random.seed(1)
    torch.manual_seed(2)
    before = (np.random.get_state()[1].copy(), random.getstate(), torch.get_rng_state())  # noqa: NPY002
    batch = items.__getitems__(keys)
    assert np.array_equal(np.random.get_state()[1], before[0])  # noqa: NPY002
    assert random.getstate() == before[1] and torch.equal(torch.get_rng_state(), before[2])
    assert batch == [items[k] for k in keys]
    loader = torch.utils.data.DataLoader(items, batch_sampler=[keys], collate_fn=list)
    assert next(iter(loader)) == batch  # the DataLoader takes the batch path


def test_collate_adds_padded_action_tokens():
    chunk_long = np.full((5, 7), 0.9, np.float32)
    chunk_short = np.full((5, 7), -1.0, np.float32)  # all bins 0 -> trimmed to one token
    collate = ActionTokenCollate(lambda s: {"n": len(s)}, ToyTokenizer())
    batch = collate([{"actions": chunk_long}, {"actions": chunk_short}])
    tokens = batch["action_tokens"]
    assert tokens.dtype == torch.long and tokens.shape == (2, 5)
    assert tokens[0].tolist() == [15] * 5 and tokens[1].tolist() == [0, -100, -100, -100, -100]
    assert pad_token_ids([[1], [2, 3]]).tolist() == [[1, -100], [2, 3]]
