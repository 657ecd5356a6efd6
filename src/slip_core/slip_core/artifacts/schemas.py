"""Every file format the stack reads from a user, as a JSON Schema, and the one check applied at the edge.

A document is checked in three stages before any other code touches it: its size in bytes, its
nesting depth (scanned from the text, before a parser recurses into it) and then its shape against
the schema (``jsonschema``, draft 2020-12).  Every failure is one line naming the file, the field as a
JSON path, and what was expected (:class:`DocumentError`).  The formats:

- ``manifest.json`` of a models directory (:data:`MANIFEST_SCHEMA`);
- the JSON header inside each model ``.npz`` (:data:`HEADER_SCHEMAS`, by format string);
- a bag's ``metadata.yaml`` (:data:`METADATA_YAML_SCHEMA`), as rosbag2 writes it.
"""

from __future__ import annotations

import json
import os
from typing import Any

MANIFEST_FORMAT = "slip-models/1"
SURROGATE_FORMAT = "slip-surrogate/1"
LAW_FORMAT_2D = "slip-deadbeat-law/1"
LAW_FORMAT_3D = "slip-deadbeat-poly/1"
BRANCHES_FORMAT_3D = "slip-deadbeat-branches/1"

#: Size limits in bytes, checked before a document is read into a parser.
MAX_MANIFEST_BYTES = 4 << 20
MAX_HEADER_BYTES = 1 << 20
MAX_METADATA_YAML_BYTES = 4 << 20
#: Sum of the uncompressed array sizes in one model npz (a zip bomb is refused before it inflates).
MAX_NPZ_BYTES = 256 << 20
#: Deepest nesting of objects/arrays (mappings/sequences) accepted in any document.
MAX_DEPTH = 32
#: Longest message shown for a failing field (a schema error can quote a whole object).
_MAX_MESSAGE = 160


class DocumentError(ValueError):
    """A document is too large, too deep, not parseable or not of its schema (one line, file and field)."""


# ------------------------------------------------------------------------------ schemas
_NUMBER = {"type": "number"}
_NAME = {"type": "string", "pattern": r"^[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}$",
         "description": "a name of letters, digits, '_', '.', '+' and '-' (at most 64)"}
_NAMES = {"type": "array", "items": {"type": "string", "maxLength": 64}, "maxItems": 64}
_INTERVALS = {"type": "array", "maxItems": 64,
              "items": {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2}}
_VECTOR = {"type": "array", "items": _NUMBER, "maxItems": 64}
#: A file name relative to the models directory: no absolute path, no ``..`` segment, no NUL.
_RELATIVE_FILE = {"type": "string", "minLength": 1, "maxLength": 255,
                  "pattern": r"^(?!/)(?!\\)(?!.*(^|[/\\])\.\.([/\\]|$))[^\x00]+$",
                  "description": "a relative path that stays inside its directory (no leading '/', no '..')"}
_PARAMS = {"type": "object", "maxProperties": 16,
           "additionalProperties": {"type": "number"},
           "required": ["mass", "leg_length", "stiffness", "gravity"]}

MANIFEST_SCHEMA: dict = {
    "type": "object",
    "required": ["format", "models"],
    "properties": {
        "format": {"const": MANIFEST_FORMAT},
        "models": {
            "type": "object", "maxProperties": 256,
            "propertyNames": _NAME,
            "additionalProperties": {
                "type": "object",
                "required": ["file", "sha256", "kind", "params"],
                "properties": {
                    "file": _RELATIVE_FILE,
                    "sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$",
                               "description": "64 lowercase hex digits"},
                    "kind": {"type": "string", "maxLength": 64},
                    "params": _PARAMS,
                    "bytes": {"type": "integer", "minimum": 0},
                    "domain": _INTERVALS,
                    "metrics_test": {"type": "object", "maxProperties": 64, "additionalProperties": {
                        "type": "object", "additionalProperties": {"type": "number"}}},
                    "control_names": _NAMES,
                    "state_names": _NAMES,
                },
            },
        },
        "datasets": {"type": "object"},
        "seed": {"type": "integer"},
        "library_versions": {"type": "object", "additionalProperties": {"type": ["string", "null"]}},
    },
}

_HEADER_BASE = {"format": {"type": "string"}, "kind": {"type": "string"}, "params": _PARAMS}

HEADER_SCHEMAS: dict[str, dict] = {
    SURROGATE_FORMAT: {
        "type": "object",
        "required": ["format", "kind", "state_names", "control_names", "output_names", "params", "domain"],
        "properties": {**_HEADER_BASE, "format": {"const": SURROGATE_FORMAT},
                       "kind": {"enum": ["p2", "gp", "nn"]},
                       "state_names": _NAMES, "control_names": _NAMES, "output_names": _NAMES,
                       "domain": _INTERVALS, "info": {"type": "object"}},
    },
    LAW_FORMAT_2D: {
        "type": "object",
        "required": ["format", "kind", "params", "x_star"],
        "properties": {**_HEADER_BASE, "format": {"const": LAW_FORMAT_2D}, "x_star": _VECTOR,
                       "stiffness_bounds": {**_VECTOR, "minItems": 2, "maxItems": 2},
                       "theta_bounds": {**_VECTOR, "minItems": 2, "maxItems": 2}},
    },
    LAW_FORMAT_3D: {
        "type": "object",
        "required": ["format", "kind", "params", "box", "x_star", "u_star"],
        "properties": {**_HEADER_BASE, "format": {"const": LAW_FORMAT_3D},
                       "box": {**_INTERVALS, "minItems": 4, "maxItems": 4},
                       "x_star": {**_VECTOR, "minItems": 5, "maxItems": 5},
                       "u_star": {**_VECTOR, "minItems": 4, "maxItems": 4}},
    },
    BRANCHES_FORMAT_3D: {
        "type": "object",
        "required": ["format", "kind", "params", "box", "x_star", "u_star", "branches"],
        "properties": {**_HEADER_BASE, "format": {"const": BRANCHES_FORMAT_3D},
                       "box": {**_INTERVALS, "minItems": 4, "maxItems": 4},
                       "x_star": {**_VECTOR, "minItems": 5, "maxItems": 5},
                       "u_star": {**_VECTOR, "minItems": 4, "maxItems": 4},
                       "branches": {"type": "array", "maxItems": 64, "items": {"type": "object"}}},
    },
}

METADATA_YAML_SCHEMA: dict = {
    "type": "object",
    "required": ["rosbag2_bagfile_information"],
    "properties": {
        "rosbag2_bagfile_information": {
            "type": "object",
            "required": ["version", "storage_identifier", "relative_file_paths"],
            "properties": {
                "version": {"type": "integer", "minimum": 1},
                "storage_identifier": {"type": "string"},
                "relative_file_paths": {"type": "array", "maxItems": 4096, "items": _RELATIVE_FILE},
                "message_count": {"type": "integer", "minimum": 0},
                "topics_with_message_count": {"type": "array"},
                "custom_data": {"type": ["object", "null"]},
            },
        },
    },
}


# ------------------------------------------------------------------------------ checks
def _short(text: str) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= _MAX_MESSAGE else text[:_MAX_MESSAGE - 3] + "..."


def one_line(text: str) -> str:
    """Return text with every control character escaped (a message from a file never spans lines)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def json_depth(text: str) -> int:
    """Return the deepest nesting of objects and arrays in JSON text, scanning without parsing."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def yaml_depth(text: str) -> int:
    """Return the deepest nesting of mappings and sequences in YAML text, from its tokens (no composing)."""
    import yaml

    depth = deepest = 0
    starts = (yaml.BlockMappingStartToken, yaml.BlockSequenceStartToken, yaml.FlowMappingStartToken,
              yaml.FlowSequenceStartToken)
    ends = (yaml.BlockEndToken, yaml.FlowMappingEndToken, yaml.FlowSequenceEndToken)
    for tok in yaml.scan(text, Loader=yaml.SafeLoader):
        if isinstance(tok, (yaml.AnchorToken, yaml.AliasToken)):
            raise DocumentError("anchors and aliases are not accepted")
        if isinstance(tok, starts):
            depth += 1
            deepest = max(deepest, depth)
            if deepest > MAX_DEPTH:
                return deepest
        elif isinstance(tok, ends):
            depth -= 1
    return deepest


def validate(doc: Any, schema: dict, where: str) -> Any:
    """Return doc unchanged if it matches schema; DocumentError naming where, the field and the rule otherwise."""
    from jsonschema import Draft202012Validator
    from jsonschema.exceptions import best_match

    err = best_match(Draft202012Validator(schema).iter_errors(doc))
    if err is None:
        return doc
    wanted = err.schema.get("description") if isinstance(err.schema, dict) else None
    message = f"{_short(repr(err.instance))}: expected {wanted}" if wanted else _short(err.message)
    raise DocumentError(one_line(f"{where}: {err.json_path}: {message}"))


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not valid JSON")


def parse_json(text: str, schema: dict, where: str, max_bytes: int) -> Any:
    """Return the JSON document in text after the size, depth and schema checks (DocumentError otherwise)."""
    if len(text) > max_bytes:
        raise DocumentError(f"{where}: {len(text)} bytes, more than the limit of {max_bytes}")
    depth = json_depth(text)
    if depth > MAX_DEPTH:
        raise DocumentError(f"{where}: nested {depth} deep, more than the limit of {MAX_DEPTH}")
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as e:
        raise DocumentError(f"{where}: not JSON ({_short(e)})") from None
    return validate(doc, schema, where)


def _read_text(path: str, max_bytes: int) -> str:
    where = path
    try:
        size = os.path.getsize(path)
        if size > max_bytes:
            raise DocumentError(f"{where}: {size} bytes, more than the limit of {max_bytes}")
        with open(path, "rb") as fh:
            raw = fh.read(max_bytes + 1)
    except OSError as e:
        raise DocumentError(f"{where}: unreadable ({e.strerror or e})") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise DocumentError(f"{where}: not UTF-8 text (byte {e.start})") from None


def load_json_file(path: str, schema: dict, max_bytes: int) -> Any:
    """Return the checked JSON document in path (DocumentError naming the file otherwise)."""
    return parse_json(_read_text(path, max_bytes), schema, path, max_bytes)


def load_yaml_file(path: str, schema: dict, max_bytes: int) -> Any:
    """Return the checked YAML document in path, loaded with the safe loader (DocumentError otherwise)."""
    import yaml

    where = path
    text = _read_text(path, max_bytes)
    try:
        depth = yaml_depth(text)
        if depth > MAX_DEPTH:
            raise DocumentError(f"{where}: nested {depth} deep, more than the limit of {MAX_DEPTH}")
        doc = yaml.safe_load(text)
    except DocumentError as e:
        raise DocumentError(f"{where}: {e}" if not str(e).startswith(where) else str(e)) from None
    except (yaml.YAMLError, RecursionError, ValueError) as e:
        raise DocumentError(f"{where}: not YAML ({_short(e)})") from None
    return validate(doc, schema, where)
