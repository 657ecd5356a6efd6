"""Every kind of model file by name: which loader reads it, and the check of a whole models directory."""

from __future__ import annotations

from collections.abc import Callable

from ..physics.params import SlipParams
from .laws import BRANCHES_KIND_3D, LAW_KIND_2D, LAW_KIND_3D, load_branch_table_3d, load_law, load_law_3d
from .manifest import ModelFileError, read_manifest
from .surrogate import KINDS, load_model


def _surrogate(name: str, models_dir: str, entry: dict) -> object:
    return load_model(name, models_dir, SlipParams.from_dict(entry["params"]))


#: kind -> loader(name, models_dir, manifest entry); a kind not listed here is refused with its name.
LOADERS: dict[str, Callable[[str, str, dict], object]] = {
    **{k: _surrogate for k in KINDS},
    LAW_KIND_2D: lambda name, d, e: load_law(name, d),
    LAW_KIND_3D: lambda name, d, e: load_law_3d(d, name),
    BRANCHES_KIND_3D: lambda name, d, e: load_branch_table_3d(d, name),
}


def verify_models(models_dir: str) -> list[dict]:
    """Return one row per manifest entry: name, kind, file, ok, problem (hash, format, kind, parameter checks)."""
    m = read_manifest(models_dir)
    rows = []
    for name, e in sorted(m["models"].items()):
        row = {"name": name, "kind": e.get("kind"), "file": e.get("file"), "ok": True, "problem": ""}
        try:
            loader = LOADERS.get(e.get("kind"))
            if loader is None:
                raise ModelFileError(f"model {name!r}: unknown kind {e.get('kind')!r}; known: {sorted(LOADERS)}")
            loader(name, models_dir, e)  # the checked load: path, sha256, format, parameters
            row["sha256"] = e["sha256"]
        except (ModelFileError, KeyError, TypeError, ValueError) as err:
            row["ok"], row["problem"] = False, str(err)
        row["metrics_test"] = e.get("metrics_test", {})
        row["bytes"] = e.get("bytes")
        rows.append(row)
    return rows
