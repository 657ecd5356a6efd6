"""The models directory's manifest and the one checked load every model loader goes through.

A models directory holds ``manifest.json`` (format ``slip-models/1``: an entry per model with its
file, sha256, kind and physical parameters) and one ``.npz`` per model.  :func:`checked_npz` is the
single path from a manifest entry to arrays: the entry exists and has the expected kind, its file
lies inside the directory, exists and matches the manifest's sha256, the npz is read with
``allow_pickle=False`` (a model file never executes code) and its header has the expected format.
"""

from __future__ import annotations

import os
import zipfile
from importlib import metadata

import numpy as np

from ..physics.params import SlipParams
from .files import file_sha256, write_json_atomic
from .schemas import (
    HEADER_SCHEMAS,
    MANIFEST_FORMAT,
    MANIFEST_SCHEMA,
    MAX_HEADER_BYTES,
    MAX_MANIFEST_BYTES,
    MAX_NPZ_BYTES,
    DocumentError,
    load_json_file,
    parse_json,
)

MANIFEST = "manifest.json"
#: Libraries whose versions are recorded with every fit (they produce and evaluate the models).
RECORDED_LIBRARIES = ("numpy", "scipy", "scikit-learn", "numba", "threadpoolctl")


class ModelFileError(ValueError):
    """A model file or manifest is missing, altered, of an unknown format or for other parameters."""


def read_manifest(models_dir: str) -> dict:
    """Return the manifest of a models directory, checked against MANIFEST_SCHEMA (ModelFileError otherwise)."""
    path = os.path.join(models_dir, MANIFEST)
    if not os.path.isfile(path):
        raise ModelFileError(f"no {MANIFEST} in {models_dir} (run `slip train`)")
    try:
        return load_json_file(path, MANIFEST_SCHEMA, MAX_MANIFEST_BYTES)
    except DocumentError as e:
        raise ModelFileError(str(e)) from None


def library_versions() -> dict:
    """Return the installed versions of RECORDED_LIBRARIES (without importing them)."""
    out = {}
    for lib in RECORDED_LIBRARIES:
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            out[lib] = None
    return out


def update_manifest(models_dir: str, entries: dict, datasets: dict, seed: int) -> dict:
    """Merge entries into the manifest (creating it), write it atomically; return it."""
    try:
        m = read_manifest(models_dir)
    except ModelFileError:
        m = {"format": MANIFEST_FORMAT, "models": {}, "datasets": {}}
    m["models"].update(entries)
    m.setdefault("datasets", {}).update(datasets)
    m["seed"] = seed
    m["library_versions"] = library_versions()
    write_json_atomic(os.path.join(models_dir, MANIFEST), m)
    return m


def entry_path(models_dir: str, entry: dict, name: str) -> str:
    """Return the absolute path of an entry's file; ModelFileError unless it lies inside models_dir."""
    f = entry.get("file")
    if not isinstance(f, str) or not f:
        raise ModelFileError(f"{MANIFEST}: model {name!r}: 'file' must be a file name, got {f!r}")
    root = os.path.realpath(models_dir)
    path = os.path.realpath(os.path.join(root, f))
    if os.path.isabs(f) or os.path.commonpath([root, path]) != root:
        raise ModelFileError(f"{MANIFEST}: model {name!r}: file {f!r} is outside the models directory")
    return path


def checked_entry(models_dir: str, name: str, kinds: tuple[str, ...], hint: str = "") -> tuple[dict, str]:
    """Return (manifest entry, file path) for a model of one of ``kinds`` whose file matches its sha256."""
    m = read_manifest(models_dir)
    e = m["models"].get(name)
    if e is None:  # every entry below has passed MANIFEST_SCHEMA: file, sha256, kind and params are typed
        raise ModelFileError(f"model {name!r} is not in {os.path.join(models_dir, MANIFEST)}; "
                             f"known: {sorted(m['models'])}{' ' + hint if hint else ''}")
    if e.get("kind") not in kinds:
        raise ModelFileError(f"model {name!r} is a {e.get('kind')!r}, expected one of {list(kinds)}")
    path = entry_path(models_dir, e, name)
    entry_params(e, name)
    if not os.path.isfile(path):
        raise ModelFileError(f"model file {path} is missing")
    want = e["sha256"]
    got = file_sha256(path)
    if got != want:
        raise ModelFileError(f"model file {e['file']}: sha256 {got[:12]}... does not match the manifest's "
                             f"{want[:12]}... (file altered or replaced)")
    return e, path


def entry_params(entry: dict, name: str) -> SlipParams:
    """Return the physical parameters a manifest entry records (ModelFileError if they are not SlipParams)."""
    try:
        return SlipParams.from_dict(entry["params"])
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFileError(f"{MANIFEST}: model {name!r}: bad params ({e})") from None


def read_npz(path: str, fmt: str, what: str) -> tuple[dict, dict[str, np.ndarray]]:
    """Return (header, arrays) of a model npz without unpickling, its header checked against HEADER_SCHEMAS[fmt].

    The uncompressed size of the members is limited before anything is inflated (MAX_NPZ_BYTES).
    """
    name = os.path.basename(path)
    try:
        with zipfile.ZipFile(path) as zf:
            inflated = sum(i.file_size for i in zf.infolist())
        if inflated > MAX_NPZ_BYTES:
            raise ModelFileError(f"model file {name}: {inflated} bytes uncompressed, more than the limit "
                                 f"of {MAX_NPZ_BYTES}")
        with np.load(path, allow_pickle=False) as z:
            text = str(z["header"])
            arrays = {k: np.array(z[k]) for k in z.files if k != "header"}
    except ModelFileError:
        raise
    except Exception as err:  # noqa: BLE001 - any parse failure is a format error
        raise ModelFileError(f"model file {name}: not {what} ({type(err).__name__}: {err})") from None
    try:
        header = parse_json(text, HEADER_SCHEMAS[fmt], f"model file {name} header", MAX_HEADER_BYTES)
    except DocumentError as e:
        raise ModelFileError(str(e)) from None
    return header, arrays


def checked_npz(models_dir: str, name: str, kinds: tuple[str, ...], fmt: str, what: str,
                hint: str = "") -> tuple[dict, dict, dict[str, np.ndarray]]:
    """Return (manifest entry, header, arrays) of a model, every check of this module applied.

    The physical parameters in the file's header must be the manifest entry's.
    """
    e, path = checked_entry(models_dir, name, kinds, hint)
    header, arrays = read_npz(path, fmt, what)
    try:
        file_params = SlipParams.from_dict(header["params"])
    except (TypeError, ValueError) as err:
        raise ModelFileError(f"model file {e['file']}: bad physical parameters ({err})") from None
    if not file_params.matches(entry_params(e, name)):
        raise ModelFileError(f"model file {e['file']}: trained for {file_params.to_dict()}, the manifest says "
                             f"{e['params']}")
    return e, header, arrays
