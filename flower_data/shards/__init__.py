"""flower_data.shards: the shard format, its writer and its one reader (no torch, no webdataset).

    format.py   member names, ShardSample / ShardInfo and their checks, sample_key, shard_name,
                encode_sample / decode_sample (the one sample decoder)
    writer.py   write_shard(s): fixed tar metadata, same samples -> same bytes, atomic rename
    reader.py   iter_tar (the one tar reader: the loader's and read_shard's), read_shard,
                sha256_file, verify_shard

A shard is a plain USTAR tar of one dataset's samples, each a group of members sharing the key
``{episode:09d}_{step:05d}``; format.py's docstring and docs/formats.md give the members.
"""

from __future__ import annotations

from flower_data.shards.format import (
    ARRAY_MEMBERS,
    IMAGE_EXT,
    META_FIELDS,
    ShardFormatError,
    ShardInfo,
    ShardSample,
    decode_sample,
    encode_sample,
    sample_key,
    shard_name,
)
from flower_data.shards.reader import (
    RawSample,
    ShardTarError,
    iter_tar,
    read_shard,
    sha256_file,
    sha256_stream,
    verify_shard,
)
from flower_data.shards.writer import write_shard, write_shards

__all__ = [
    "ARRAY_MEMBERS",
    "IMAGE_EXT",
    "META_FIELDS",
    "RawSample",
    "ShardFormatError",
    "ShardInfo",
    "ShardSample",
    "ShardTarError",
    "decode_sample",
    "encode_sample",
    "iter_tar",
    "read_shard",
    "sample_key",
    "sha256_file",
    "sha256_stream",
    "shard_name",
    "verify_shard",
    "write_shard",
    "write_shards",
]
