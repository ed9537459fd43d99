"""Files every part of the package writes the same way: strict JSON documents and sha256 digests.

One writer serves run folders, ``evaluate --json``, ``drag.json``, the tiny bundle's MANIFEST and the training runs'
history/metrics/config files, so that they all share one convention: indented strict JSON (RFC 8259: a non-finite
float is written as ``null``), replaced atomically.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON values: dataclasses as dicts of their fields, tuples as lists, numpy scalars and
    0-d arrays as Python numbers, non-finite floats as None, mapping keys as strings."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | os.PathLike, doc: Any) -> Path:
    """Write ``doc`` (see :func:`jsonable`) as indented strict JSON to ``path``: missing folders are created and the
    file is replaced atomically (a temporary file beside it, then a rename), so a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(jsonable(doc), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
