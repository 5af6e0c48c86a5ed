"""A read-only zarr 3 store over ``flower_data.fs``: zarr stores on object storage.

    LayerStore("s3://bucket/kitchen.zarr")   ──► zarr.open_group(store=..., mode="r")

Why a store of our own rather than zarr's ``FsspecStore`` over fsspec's ``ArrowFSWrapper``: that
stacks fsspec and its async wrapper between zarr and pyarrow; this store calls the layer's pyarrow
filesystem itself, so a zarr read has the clients, timeouts, retries and ``StorageError`` messages
(location and operation) of every other read of the stack, in about a hundred lines.

Keys are ``/``-joined under the store's root location. ``get`` returns None only for a key that
does not exist (zarr then uses the fill value or looks for another metadata file) and records it
in ``absent``: the reader learns a read's missing chunks from it without asking the store again
(one request per chunk, not three). Any other failure (credentials, network) is a
``fs.StorageError`` naming the key's location. The blocking pyarrow calls run in threads
(``asyncio.to_thread``), so zarr's concurrent chunk reads overlap.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Iterable
from typing import TYPE_CHECKING, Any

from zarr.abc.store import ByteRequest, OffsetByteRequest, RangeByteRequest, Store, SuffixByteRequest

from flower_data import fs

if TYPE_CHECKING:
    from zarr.core.buffer import Buffer, BufferPrototype

#: What pyarrow raises for a key that is not an object (zarr's own stores treat these as absent).
_ABSENT = (FileNotFoundError, IsADirectoryError, NotADirectoryError)


class LayerStore(Store):
    """The zarr store at ``location`` (any location of ``flower_data.fs``), read-only."""

    supports_writes = False
    supports_deletes = False
    supports_listing = True

    def __init__(self, location: str, *, read_only: bool = True) -> None:
        super().__init__(read_only=True)
        self.location = location.rstrip("/")
        self.absent: set[str] = set()  # keys a get found missing

    def with_read_only(self, read_only: bool = False) -> LayerStore:
        return type(self)(self.location)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, LayerStore) and other.location == self.location

    def __hash__(self) -> int:
        return hash(self.location)

    def __repr__(self) -> str:
        return f"LayerStore({fs.display(self.location)!r})"

    def _path(self, key: str) -> tuple[Any, str, str]:
        """(pyarrow filesystem, its path, the location for messages) of ``key``."""
        loc = fs.join(self.location, key) if key else self.location
        filesystem, path = fs.resolve(loc)
        return filesystem, path, loc

    def _get(self, key: str, byte_range: ByteRequest | None) -> bytes | None:
        filesystem, path, loc = self._path(key)
        try:
            if byte_range is None:  # one GET (a random-access file would ask for the size first)
                with filesystem.open_input_stream(path) as stream:
                    return bytes(stream.read())
            with filesystem.open_input_file(path) as f:
                size = f.size()
                if isinstance(byte_range, RangeByteRequest):
                    start, stop = byte_range.start, min(byte_range.end, size)
                elif isinstance(byte_range, OffsetByteRequest):
                    start, stop = byte_range.offset, size
                elif isinstance(byte_range, SuffixByteRequest):
                    start, stop = max(0, size - byte_range.suffix), size
                else:
                    raise TypeError(f"unexpected byte range {byte_range!r}")
                return bytes(f.read_at(max(0, stop - start), start)) if start < size else b""
        except _ABSENT:
            self.absent.add(key)
            return None
        except OSError as e:
            raise fs.StorageError(f"cannot read {fs.display(loc)}: {e}") from e

    async def get(self, key: str, prototype: BufferPrototype, byte_range: ByteRequest | None = None) -> Buffer | None:
        data = await asyncio.to_thread(self._get, key, byte_range)
        return None if data is None else prototype.buffer.from_bytes(data)

    async def get_partial_values(
        self, prototype: BufferPrototype, key_ranges: Iterable[tuple[str, ByteRequest | None]]
    ) -> list[Buffer | None]:
        return list(await asyncio.gather(*(self.get(k, prototype, r) for k, r in key_ranges)))

    def _exists(self, key: str) -> bool:
        from pyarrow import fs as pafs

        filesystem, path, loc = self._path(key)
        try:
            return bool(filesystem.get_file_info(path).type == pafs.FileType.File)
        except OSError as e:
            raise fs.StorageError(f"cannot get information on {fs.display(loc)}: {e}") from e

    async def exists(self, key: str) -> bool:
        return await asyncio.to_thread(self._exists, key)

    async def set(self, key: str, value: Buffer) -> None:
        raise ValueError(f"{self!r} is read-only")

    async def delete(self, key: str) -> None:
        raise ValueError(f"{self!r} is read-only")

    def _entries(self, prefix: str, recursive: bool) -> list[tuple[str, bool]]:
        """(name relative to ``prefix``, is a file) under the folder ``prefix``."""
        from pyarrow import fs as pafs

        filesystem, path, loc = self._path(prefix.rstrip("/"))
        try:
            infos = filesystem.get_file_info(pafs.FileSelector(path, allow_not_found=True, recursive=recursive))
        except OSError as e:
            raise fs.StorageError(f"cannot list {fs.display(loc)}: {e}") from e
        base = path.rstrip("/") + "/"
        return sorted((i.path[len(base) :], i.type == pafs.FileType.File) for i in infos if i.path.startswith(base))

    async def list(self) -> AsyncIterator[str]:
        for name, is_file in await asyncio.to_thread(self._entries, "", True):
            if is_file:
                yield name

    async def list_prefix(self, prefix: str) -> AsyncIterator[str]:
        # Keys that start with ``prefix``: those under its folder part, filtered by the rest.
        folder = prefix.rsplit("/", 1)[0] if "/" in prefix else ""
        for name, is_file in await asyncio.to_thread(self._entries, folder, True):
            key = f"{folder}/{name}" if folder else name
            if is_file and key.startswith(prefix):
                yield key

    async def list_dir(self, prefix: str) -> AsyncIterator[str]:
        for name, _ in await asyncio.to_thread(self._entries, prefix, False):
            yield name
