"""A models directory as bytes: what a sweep sends to its workers instead of a path.

A worker on another machine cannot read the client's ``models/``.  :class:`ModelBundle` carries
the manifest and every file it lists as bytes; :meth:`ModelBundle.unpack` checks each file
against the manifest's sha256 before writing it into a private directory of the worker, where
the usual checked loaders (:mod:`slip_core.artifacts.manifest`) read it as they read any models
directory.  The bundle's identity is the sha256 of its manifest, which names every file's hash.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass

from .files import atomic_write
from .manifest import MANIFEST, ModelFileError, entry_path, read_manifest
from .schemas import MANIFEST_SCHEMA, MAX_MANIFEST_BYTES, MAX_NPZ_BYTES, DocumentError, parse_json


@dataclass(frozen=True)
class ModelBundle:
    """The manifest's bytes and {file name: bytes} for every model it lists."""

    manifest: bytes
    files: dict[str, bytes]

    @classmethod
    def from_dir(cls, models_dir: str) -> ModelBundle:
        """Return the bundle of a models directory (every file checked against the manifest's sha256)."""
        read_manifest(models_dir)  # schema and size checks, one line on failure
        with open(os.path.join(models_dir, MANIFEST), "rb") as fh:
            manifest = fh.read()
        bundle = cls(manifest, {})
        for name, e in bundle.entries().items():
            path = entry_path(models_dir, e, name)
            if not os.path.isfile(path):
                raise ModelFileError(f"model file {path} is missing")
            if os.path.getsize(path) > MAX_NPZ_BYTES:
                raise ModelFileError(f"model file {e['file']}: larger than the limit of {MAX_NPZ_BYTES} bytes")
            with open(path, "rb") as fh:
                bundle.files[e["file"]] = fh.read()
        bundle.check()
        return bundle

    @property
    def sha256(self) -> str:
        """Return the hex sha256 of the manifest (it names the sha256 of every file)."""
        return hashlib.sha256(self.manifest).hexdigest()

    def entries(self) -> dict[str, dict]:
        """Return the manifest's model entries, the manifest checked against its schema."""
        try:
            doc = parse_json(self.manifest.decode("utf-8", errors="replace"), MANIFEST_SCHEMA, MANIFEST,
                             MAX_MANIFEST_BYTES)
        except DocumentError as e:
            raise ModelFileError(str(e)) from None
        return doc["models"]

    def model_hashes(self) -> dict[str, str]:
        """Return {model name: sha256} as the manifest lists them."""
        return {n: e["sha256"] for n, e in sorted(self.entries().items())}

    def check(self) -> None:
        """Raise ModelFileError unless every listed file is present with the manifest's sha256."""
        for name, e in self.entries().items():
            blob = self.files.get(e["file"])
            if blob is None:
                raise ModelFileError(f"model bundle: file {e['file']!r} of model {name!r} is missing")
            got = hashlib.sha256(blob).hexdigest()
            if got != e["sha256"]:
                raise ModelFileError(f"model bundle: {e['file']}: sha256 {got[:12]}... does not match the "
                                     f"manifest's {e['sha256'][:12]}... (altered in transit)")

    def unpack(self, root: str | None = None) -> str:
        """Return a models directory holding this bundle, written once per process (checked first)."""
        self.check()
        base = root or os.path.join(tempfile.gettempdir(), f"slip-models-{os.getuid()}")
        d = os.path.join(base, self.sha256[:16])
        if _read_bytes(os.path.join(d, MANIFEST)) == self.manifest:
            return d  # the same manifest: the loaders check every file against its sha256
        os.makedirs(d, mode=0o700, exist_ok=True)
        for fname, blob in self.files.items():
            path = os.path.join(d, fname)
            entry_path(d, {"file": fname}, fname)  # stays inside d
            with atomic_write(path) as fh:
                fh.write(blob)
        with atomic_write(os.path.join(d, MANIFEST)) as fh:
            fh.write(self.manifest)
        return d


def _read_bytes(path: str) -> bytes | None:
    """Return the bytes of path, or None when it cannot be read."""
    try:
        with open(path, "rb") as fh:
            return fh.read(MAX_MANIFEST_BYTES + 1)
    except OSError:
        return None
