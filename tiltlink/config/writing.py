"""Writing a config file back: settings changed with comments and layout kept, the file replaced atomically."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def updated_toml(text: str, changes: Mapping[tuple[str, str], Any]) -> str:
    """TOML text with each (section, key) set to its value, comments and layout kept (tomlkit).

    Missing sections and keys are added. Raises ValueError when the text is not TOML.
    """
    import tomlkit  # only the commands that write a config file need it

    try:
        doc = tomlkit.parse(text)
    except tomlkit.exceptions.TOMLKitError as exc:
        raise ValueError(str(exc)) from exc
    for (section, key), value in changes.items():
        table = doc.get(section)
        if table is None:
            table = tomlkit.table()
            doc[section] = table
        table[key] = value
    return tomlkit.dumps(doc)


def write_text_atomically(path: Path, text: str) -> None:
    """Writes beside path, then renames over it: a crash never leaves half a file. Raises OSError."""
    partial = path.with_name(path.name + ".partial")
    try:
        partial.write_text(text, encoding="utf-8")
        os.replace(partial, path)
    finally:
        if partial.exists():
            partial.unlink()


__all__ = [
    "updated_toml",
    "write_text_atomically",
]
