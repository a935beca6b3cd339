"""The docs a reader relies on: every module in the code map, no reference to a file the reader does not have."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _modules() -> list[str]:
    found = [p.relative_to(ROOT).as_posix() for p in (ROOT / "tiltlink").rglob("*.py")]
    found += [p.relative_to(ROOT).as_posix() for p in (ROOT / "drivers").glob("*.py")]
    return sorted(m for m in found if not m.endswith("__init__.py") or m.count("/") == 1)


def test_every_module_is_in_the_code_map_and_every_entry_exists():
    design = (ROOT / "docs" / "design.md").read_text(encoding="utf-8")
    code_map = design[design.index("## Code map") :]
    listed = set(re.findall(r"^\| `([^`]+)`", code_map, flags=re.M))
    for module in _modules():
        assert module in listed, f"{module} is missing from docs/design.md's code map"
    for entry in listed:
        assert (ROOT / entry).exists(), f"docs/design.md's code map lists {entry}, which does not exist"


def test_code_and_docs_cite_the_design_page_not_a_spec_the_reader_lacks():
    paths = [*ROOT.joinpath("tiltlink").rglob("*.py"), *ROOT.joinpath("drivers").glob("*.py")]
    paths += [*ROOT.joinpath("docs").glob("*.md"), ROOT / "README.md", ROOT / "config" / "tiltlink.toml"]
    for path in paths:
        text = path.read_text(encoding="utf-8")
        assert "SPEC §" not in text and "SPEC.md" not in text, path
