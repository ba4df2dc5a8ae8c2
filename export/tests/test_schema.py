"""The bundle contract, written once: ``runtime/manifest.schema.json``.

What the exporter writes validates against it (jsonschema), and the
exporter's reader agrees with it field by field: a manifest without a field
is refused exactly where the schema's ``x-required-by`` names the exporter,
and a required field out of its ``const``, ``enum`` or range is refused.
``tests/schema.rs`` holds the runtime's ``Manifest::parse`` to the same
file, so a field added or made required on one side and not the other
fails a test on that side.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from statedrive_export.bundle import load_manifest
from statedrive_export.errors import BundleError

ROOT = Path(__file__).resolve().parents[2]
SCHEMA = json.loads((ROOT / "runtime" / "manifest.schema.json").read_text())
REFERENCE = ROOT / "runtime" / "reference"


def validator() -> jsonschema.Draft202012Validator:
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    return jsonschema.Draft202012Validator(SCHEMA)


def fields(schema: dict[str, Any], value: Any, at: tuple[Any, ...] = ()) -> Iterator[tuple[tuple[Any, ...], dict[str, Any]]]:
    """Every property the schema declares that ``value`` holds, with its
    path: into objects' properties, the first item of arrays, and the first
    entry of maps (``files``)."""
    if isinstance(value, dict):
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                yield (*at, key), sub
                yield from fields(sub, value[key], (*at, key))
        extra = schema.get("additionalProperties")
        if isinstance(extra, dict) and value:
            first = next(iter(value))
            yield from fields(extra, value[first], (*at, first))
    elif isinstance(value, list) and value and isinstance(schema.get("items"), dict):
        yield from fields(schema["items"], value[0], (*at, 0))


_DROP = object()


def edit(m: Any, path: tuple[Any, ...], value: Any = _DROP) -> Any:
    """A copy of ``m`` with the field at ``path`` set to ``value``, or removed."""
    m = copy.deepcopy(m)
    o = m
    for k in path[:-1]:
        o = o[k]
    if value is _DROP:
        del o[path[-1]]
    else:
        o[path[-1]] = value
    return m


def wrong(sub: dict[str, Any]) -> Any | None:
    """A value the schema refuses for this property, or None."""
    if "const" in sub:
        c = sub["const"]
        return c + "x" if isinstance(c, str) else [] if isinstance(c, list) else c + 1 if type(c) is int else None
    if "enum" in sub:
        return "no-such-value" if all(isinstance(e, str) for e in sub["enum"]) else 999
    if sub.get("type") == "integer" and "maximum" in sub:
        return sub["maximum"] + 1
    return None


def refused(folder: Path, manifest: Any) -> bool:
    (folder / "manifest.json").write_text(json.dumps(manifest))
    try:
        load_manifest(folder)
    except BundleError:
        return True
    return False


@pytest.fixture(params=["init", "reference"])
def manifest(request, bundle_dir) -> Any:
    folder = bundle_dir if request.param == "init" else REFERENCE
    return json.loads((folder / "manifest.json").read_text())


def test_what_the_exporter_writes_validates_against_the_schema(manifest):
    errors = [f"{e.json_path}: {e.message}" for e in validator().iter_errors(manifest)]
    assert errors == []
    # The schema is strict where the exporter writes: a field it does not
    # know is an error, so a new field must be written into the schema too.
    extra = edit(manifest, ("model", "new_field"), 1)
    assert any("new_field" in e.message for e in validator().iter_errors(extra))


def test_the_exporter_refuses_exactly_what_the_schema_says_it_needs(manifest, tmp_path):
    mismatches = []
    probed = 0
    for path, sub in fields(SCHEMA, manifest):
        if isinstance(path[-1], int):
            continue
        probed += 1
        needs = "exporter" in sub.get("x-required-by", [])
        name = ".".join(map(str, path))
        if refused(tmp_path, edit(manifest, path)) != needs:
            mismatches.append(
                f"{name}: the exporter {'accepts' if needs else 'refuses'} a manifest without it; x-required-by says {sub.get('x-required-by')}"
            )
        bad = wrong(sub)
        if needs and bad is not None and not refused(tmp_path, edit(manifest, path, bad)):
            mismatches.append(f"{name}: the exporter accepts {bad!r}, which the schema refuses")
    assert probed > 60
    assert mismatches == [], "\n".join(mismatches)
