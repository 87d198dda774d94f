"""The physics numbers the docs quote cannot drift: each is marked ``TEXT<!--n:KEY-->`` in the Markdown, equals
``docs/physics_numbers.json[KEY]``, and (but for the full-atlas group) is recomputed here by
``docs/physics_numbers.py``."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
MARK = re.compile(r"<!--n:(\w+)-->")
NUMBERS = json.loads((ROOT / "docs" / "physics_numbers.json").read_text())
FLAT = {k: v for group in NUMBERS.values() for k, v in group.items()}


def _numbers_module():
    spec = importlib.util.spec_from_file_location("docs_numbers", ROOT / "docs" / "physics_numbers.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_marked_number_is_the_recorded_one():
    seen = set()
    for path in DOCS:
        doc = path.read_text()
        for m in MARK.finditer(doc):
            key = m.group(1)
            assert key in FLAT, f"{path.name}: {key} is not in docs/physics_numbers.json"
            before = doc[: m.start()]
            shown = before[-len(FLAT[key]) - 12:]
            assert before.endswith(FLAT[key]), f"{path.name}: {key}: ...{shown!r}, the script gives {FLAT[key]!r}"
            # the whole number: no digit or decimal point glued in front of it
            assert not re.search(r"[\d.]$", before[: len(before) - len(FLAT[key])]), f"{path.name}: {key}: {shown!r}"
            seen.add(key)
    assert len(seen) >= 20  # the docs quote them; a marker lost in an edit shows here


@pytest.mark.slow
@pytest.mark.parametrize("group", ["closed", "points", "lines", "margins", "quick"])
def test_the_recorded_numbers_are_recomputed(group):
    new = _numbers_module().compute(groups=[group])[group]
    assert new == NUMBERS[group]
