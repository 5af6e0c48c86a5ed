"""The one atomic JSON writer, for the build's records and outputs and the trainer's run files.

Written by ``fs.write_bytes``: a local path through a temporary file, fsync and rename; a remote
location (``s3://``, ``gs://``, ... see ``flower_data.fs``) as one whole object.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

from flower_data import fs


def write_json_atomic(
    path: str | os.PathLike[str],
    obj: Any,
    *,
    indent: int | None = None,
    default: Callable[[Any], Any] | None = None,
) -> None:
    """Write ``obj`` as sorted-key JSON (compact, or indented by ``indent``) to ``path`` through
    ``fs.write_bytes``: locally a temporary file beside it (``.<name>.<pid>.<random>.tmp``), fsync,
    rename, so a reader sees the old file or the whole new one and a crash leaves at most the
    temporary file (the build's cleanup knows its name); a failed write (a full disk) removes it and
    names ``path`` in its error. A remote ``path`` is one upload: the object appears whole or not at all."""
    if indent is None:
        text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=default)
    else:
        text = json.dumps(obj, indent=indent, sort_keys=True, default=default)
    fs.write_bytes(path, (text + "\n").encode("utf-8"))
