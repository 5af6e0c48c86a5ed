"""LoaderConfig: everything that fixes a rank's batch sequence, plus how to reach the shards."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True, kw_only=True)
class LoaderConfig:
    """Everything that fixes a rank's batch sequence, plus how to reach the shards."""

    batch_size: int
    """Samples per batch on this rank."""
    rank: int
    """This process's rank (accelerator.process_index)."""
    world_size: int
    """Number of ranks (accelerator.num_processes)."""
    num_workers: int
    """DataLoader worker processes; 0 reads in the main process. Fixes streams_per_rank = max(1, it)."""
    seed: int
    """Seed of mixing, shard order, shuffle windows and augmentation."""
    train: bool
    """Augmentation on (training) or off (evaluation)."""
    shuffle_buffer: int
    """Shuffle window: samples held per dataset per stream."""
    views: tuple[str, ...]
    """Image views in every batch."""
    cache_dir: str | None
    """Local folder where whole remote shards (http(s), s3, gs, hf) are cached, checked against the
    index's SHA-256 as they download (None: stream them)."""
    cache_limit_bytes: int | None
    """Size limit of the cache (least recently used shards are evicted; the shard in use is kept, so
    the cache may exceed it by one shard); None = unlimited."""
    retries: int
    """Attempts per remote shard read before its samples are skipped (connection_error, http_error, ...)."""
    retry_delay: float
    """Seconds before the first retry (doubling after each)."""
    prefetch_factor: int
    """Batches each worker prepares ahead."""
    pin_memory: bool
    """Pin batch memory (for GPU transfer)."""
    verify: bool = True
    """Check every shard against the index's SHA-256 (checksum_mismatch) and every sample's values
    against the contract (bad_values); docs/streaming.md, Integrity, says when and what it costs."""
    stall_timeout_s: int = 30
    """Seconds a remote read may go without a byte (or stay below 1 KiB/s) before it is aborted,
    then retried, then skipped as connection_error."""
    augment_on: Literal["worker", "device"] = "worker"
    """Where training augmentation runs: "worker" applies it while filling the batch; "device" draws
    the same parameters, ships them in the batch (batch.DeviceAugmentBatch) and leaves the images as
    decoded, for the trainer to apply on its device. Never changes which samples come, or the draws."""

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.world_size < 1 or not 0 <= self.rank < self.world_size:
            raise ValueError(f"need 0 <= rank < world_size, got rank={self.rank} world_size={self.world_size}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.shuffle_buffer < 1:
            raise ValueError(f"shuffle_buffer must be >= 1, got {self.shuffle_buffer}")
        if not self.views:
            raise ValueError("views must name at least one image view, e.g. ('primary',)")
        if self.cache_limit_bytes is not None and self.cache_limit_bytes < 1:
            raise ValueError(f"cache_limit_bytes must be >= 1 or None, got {self.cache_limit_bytes}")
        if self.retries < 1:
            raise ValueError(f"retries must be >= 1, got {self.retries}")
        if self.augment_on not in ("worker", "device"):
            raise ValueError(f"augment_on must be 'worker' or 'device', got {self.augment_on!r}")
        if not isinstance(self.stall_timeout_s, int) or self.stall_timeout_s < 1:
            raise ValueError(f"stall_timeout_s must be a whole number of seconds >= 1, got {self.stall_timeout_s!r}")

    @property
    def streams_per_rank(self) -> int:
        return max(1, self.num_workers)
