"""Safe file writing: every artefact is written to a temporary sibling and renamed into place."""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO


@contextmanager
def atomic_write(path: str, mode: str = "wb") -> Iterator[IO]:
    """Yield a handle to a temporary file next to path; rename it to path on success, delete it on error.

    A failed or interrupted write therefore never leaves a partial file under the final name.
    """
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".partial")
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def file_sha256(path: str) -> str:
    """Return the hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def default_models_dir() -> str:
    """Return the models directory: $SLIP_MODELS, else $SLIP_ROOT/models, else the installed share, else ./models.

    The share is ``share/slip_bringup/models`` of the first AMENT_PREFIX_PATH prefix that has one (what
    ament_index_python's get_package_share_directory returns), so installed nodes find the models from
    any working directory.
    """
    env = os.environ.get("SLIP_MODELS")
    if env:
        return env
    root = os.environ.get("SLIP_ROOT")
    if root:
        return os.path.join(root, "models")
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        share = os.path.join(prefix, "share", "slip_bringup", "models")
        if os.path.isfile(os.path.join(share, "manifest.json")):
            return share
    return "models"


def write_json_atomic(path: str, data: dict) -> None:
    """Write data as indented, key-sorted JSON (no NaN) to path atomically."""
    import json

    with atomic_write(path, "w") as fh:
        json.dump(data, fh, indent=2, sort_keys=True, allow_nan=False)
        fh.write("\n")
