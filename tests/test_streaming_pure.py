"""Pure parts of the loader: mixing, partitioning, windows, worker schedule, elastic positions (no I/O)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from flower_data.streaming.mixing import batch_choices, mix_choices, normalised_weights
from flower_data.streaming.partition import DatasetPartition, elastic_position, stream_slice, worker_batches

PAPER = [28.62, 24.68, 23.50, 6.15, 5.94, 4.41, 4.07, 2.64]


@pytest.mark.parametrize("rank", [0, 3])
def test_mixing_shares_over_100k_within_half_a_point(rank: int) -> None:
    shares = np.asarray(PAPER) / sum(PAPER)
    d = mix_choices(PAPER, seed=7, rank=rank, start=0, count=100_000)
    got = np.bincount(d, minlength=len(PAPER)) / d.size
    assert np.max(np.abs(got - shares)) < 0.005
    # Low discrepancy: far tighter than i.i.d. draws (whose std here is ~0.14 pp).
    assert np.max(np.abs(got - shares)) < 0.0005


def test_mixing_every_batch_holds_the_shares() -> None:
    shares = np.asarray(PAPER) / sum(PAPER)
    for b in range(50):
        d = batch_choices(PAPER, seed=1, rank=0, batch=b, batch_size=256)
        counts = np.bincount(d, minlength=len(PAPER))
        assert np.all(np.abs(counts - shares * 256) <= 3), (b, counts, shares * 256)


def test_mixing_is_a_pure_function_of_the_counter() -> None:
    whole = mix_choices([1, 2, 3], seed=5, rank=1, start=0, count=1000)
    parts = np.concatenate([mix_choices([1, 2, 3], seed=5, rank=1, start=s, count=100) for s in range(0, 1000, 100)])
    np.testing.assert_array_equal(whole, parts)
    other_rank = mix_choices([1, 2, 3], seed=5, rank=2, start=0, count=1000)
    assert (whole != other_rank).any()  # a rotated sequence: different slots, the same shares
    # Hand check of the definition: u_n = frac(c + n g) in 64-bit integers.
    from flower_data.streaming.mixing import rank_offset

    c = int(rank_offset(5, 1))
    for n in (0, 1, 999):
        u = ((c + n * 0x9E3779B97F4A7C15) % 2**64) / 2**64
        assert whole[n] == int(np.searchsorted(np.cumsum([1 / 6, 2 / 6, 3 / 6]), u, side="right"))


def test_mixing_rejects_bad_weights() -> None:
    for w in ([], [1.0, 0.0], [1.0, float("nan")], [-1.0]):
        with pytest.raises(ValueError, match="mixing weights"):
            normalised_weights(w)


@pytest.mark.parametrize("total,streams", [(10, 1), (10, 3), (10, 4), (7, 7), (100, 6), (3, 4)])
def test_stream_slices_tile_the_epoch(total: int, streams: int) -> None:
    slices = [stream_slice(total, streams, s) for s in range(streams)]
    if total < streams:
        assert all(sl == (0, total) for sl in slices)
        return
    covered = [i for a, b in slices for i in range(a, b)]
    assert covered == list(range(total))
    sizes = [b - a for a, b in slices]
    assert max(sizes) - min(sizes) <= 1


def _epoch_samples(part: DatasetPartition, epoch: int) -> list[tuple[int, int]]:
    """(shard, index) of every position of one epoch of one stream, via the windows."""
    out = []
    for q in range(epoch * part.length, (epoch + 1) * part.length):
        w, off = part.window_at(q)
        slot = int(w.order[off])
        for p in w.pieces:
            if slot < p.stop - p.start:
                out.append((p.shard, p.start + slot))
                break
            slot -= p.stop - p.start
    return out


@pytest.mark.parametrize(
    "shards,world,workers,window",
    list(itertools.product([(5, 7, 3), (40,), (6, 6, 6, 6, 6, 6)], [1, 2, 3], [1, 2], [1, 4, 16])),
)
def test_partition_grid_each_sample_once_per_epoch(
    shards: tuple[int, ...], world: int, workers: int, window: int
) -> None:
    """Over ranks x workers: every sample exactly once per epoch, also when shards are fewer than streams."""
    streams = world * workers
    for epoch in (0, 1):
        seen: list[tuple[int, int]] = []
        for rank in range(world):
            for w in range(workers):
                part = DatasetPartition(
                    seed=3,
                    dataset=1,
                    shard_samples=shards,
                    num_streams=streams,
                    stream=rank * workers + w,
                    window=window,
                )
                seen += _epoch_samples(part, epoch)
        assert sorted(seen) == [(s, i) for s, n in enumerate(shards) for i in range(n)]


def test_partition_epochs_and_windows_are_shuffled_but_windows_stay_local() -> None:
    part = DatasetPartition(seed=0, dataset=0, shard_samples=(50, 50, 50, 50), num_streams=1, stream=0, window=10)
    e0, e1 = _epoch_samples(part, 0), _epoch_samples(part, 1)
    assert e0 != e1 and sorted(e0) == sorted(e1)
    # Within a window of 10 positions, the samples come from 10 consecutive global positions.
    w, _ = part.window_at(20)
    assert sum(p.stop - p.start for p in w.pieces) == 10 and sorted(w.order.tolist()) == list(range(10))
    assert w.order.tolist() != list(range(10))


def test_partition_rejects_empty_dataset() -> None:
    with pytest.raises(ValueError, match="no samples"):
        DatasetPartition(seed=0, dataset=2, shard_samples=(0, 0), num_streams=2, stream=0, window=4)


@pytest.mark.parametrize("start", [0, 1, 5, 6])
def test_worker_batches_follow_the_dataloader_round_robin(start: int) -> None:
    k = 3
    # DataLoader order: worker 0, 1, 2, 0, 1, 2, ... Each worker w yields first + i * k.
    order = []
    firsts = [worker_batches(start_batch=start, num_workers=k, worker=w) for w in range(k)]
    for i in range(4):
        for w in range(k):
            logical, first = firsts[w]
            b = first + i * k
            assert b % k == logical
            order.append(b)
    assert order == list(range(start, start + 4 * k))


def test_elastic_position_keeps_epoch_and_fraction() -> None:
    # Two old streams of 50 samples each, at 60 and 70 (epoch 1, 10/50 and 20/50 in): mean 1.3 epochs.
    assert elastic_position([60, 70], [50, 50], 100) == 130
    assert elastic_position([0, 0], [50, 50], 100) == 0
    assert elastic_position([], [], 100) == 0
