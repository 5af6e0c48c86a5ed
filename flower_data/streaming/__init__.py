"""flower_data.streaming: the weighted streaming mixture loader over a soup's shards.

Stages (one module each)::

    mixing.py     which dataset each sample slot draws from   (pure: seed, rank, sample counter)
    partition.py  which samples each (rank, worker) stream reads, in which order (pure: positions)
    reader.py     raw tar members of shard runs, local / http(s) / cached, checked against soup.json's
                  SHA-256, every remote read bounded in time, faults as markers
    decode.py     decode, augment, collate rows into the batch contract
    loader.py     SoupStream (one stream) and FlowerLoader (a rank's iterator, state, stats)

The public entry is :func:`make_loader`; docs/streaming.md states the semantics exactly.
"""

from __future__ import annotations

from flower_data.streaming.decode import prompt
from flower_data.streaming.loader import FlowerLoader, LoaderConfig, SoupStream, make_loader
from flower_data.streaming.mixing import batch_choices, mix_choices
from flower_data.streaming.partition import DatasetPartition, stream_slice, worker_batches

__all__ = [
    "DatasetPartition",
    "FlowerLoader",
    "LoaderConfig",
    "SoupStream",
    "batch_choices",
    "make_loader",
    "mix_choices",
    "prompt",
    "stream_slice",
    "worker_batches",
]
