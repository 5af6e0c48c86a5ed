"""The one atomic JSON writer, for the build's records and outputs and the trainer's run files.

A local path is written through a temporary file, fsync and rename; a remote location
(``s3://``, ``gs://``, ... see ``flower_data.fs``) as one whole object (``fs.write_bytes``).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flower_data import fs


def write_json_atomic(
    path: str | os.PathLike[str],
    obj: Any,
    *,
    indent: int | None = None,
    default: Callable[[Any], Any] | None = None,
) -> None:
    """Write ``obj`` as sorted-key JSON (compact, or indented by ``indent``) to ``.<name>.<pid>.tmp``
    beside ``path``, fsync it, then rename it over ``path``: a reader sees the old file or the whole
    new one, and a crash leaves at most the temporary file (the build's cleanup knows its name).
    A failed write (a full disk) removes the temporary file and names ``path`` in its error. A remote
    ``path`` is one upload of the same bytes: the object appears whole or not at all."""
    if indent is None:
        text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=default)
    else:
        text = json.dumps(obj, indent=indent, sort_keys=True, default=default)
    if fs.is_remote(path):
        fs.write_bytes(path, (text + "\n").encode("utf-8"))
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
    try:
        with open(tmp, "w") as f:
            f.write(text + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        # The error of a write to an open file names no file: name the one we were writing.
        if isinstance(e, OSError) and e.filename is None and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise
