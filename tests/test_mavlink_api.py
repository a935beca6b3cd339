"""The MAVLink side's layout (docs/design.md code map): public names, module sizes, which way imports point."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import tiltlink.mavlink

PACKAGE = Path(tiltlink.mavlink.__file__).parent

PUBLIC = {
    "link": ["FAILED", "Link", "NO_PEER", "SENT", "SKIPPED", "one_line", "open_link"],
    "wire": [
        "STATUSTEXT_MAX_BYTES",
        "STATUSTEXT_PREFIX",
        "SigningMAVLink",
        "TickMessage",
        "boot_ms",
        "new_mavlink",
        "statustext_bytes",
        "time_boot_ms",
    ],
    "connection": [
        "DEFAULT_SYSTEM_ID",
        "ERROR_LOG_INTERVAL_S",
        "MavlinkConnection",
        "MavlinkCounters",
        "SEVERITIES",
        "STATUSTEXT_QUEUE",
    ],
    "input": ["MavlinkInput"],
    "output": ["MavlinkOutput"],
}

# The layers, lowest first: a module imports only modules before it (link and wire: neither of the other).
LAYERS = ["link", "wire", "connection", "input", "output"]


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_public_names_are_listed_and_defined_where_they_are_listed(module: str) -> None:
    mod = importlib.import_module(f"tiltlink.mavlink.{module}")
    assert sorted(mod.__all__) == sorted(PUBLIC[module])
    for name in mod.__all__:
        obj = getattr(mod, name)
        if callable(obj):  # classes and functions live in the module that lists them, not re-exported
            assert obj.__module__ == mod.__name__, f"{module}.{name} is {obj.__module__}'s"


def test_mavlink_output_is_the_layers_stacked() -> None:
    from tiltlink.mavlink.connection import MavlinkConnection
    from tiltlink.mavlink.input import MavlinkInput
    from tiltlink.mavlink.output import MavlinkOutput

    assert MavlinkOutput.__mro__[1:3] == (MavlinkInput, MavlinkConnection)


def test_no_mavlink_module_is_over_400_lines() -> None:
    sizes = {path.name: len(path.read_text(encoding="utf-8").splitlines()) for path in PACKAGE.glob("*.py")}
    assert {name: n for name, n in sizes.items() if n > 400} == {}


def _mavlink_imports(module: str) -> set[str]:
    tree = ast.parse((PACKAGE / f"{module}.py").read_text(encoding="utf-8"))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("tiltlink.mavlink."):
            found.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            found.update(a.name.split(".")[2] for a in node.names if a.name.startswith("tiltlink.mavlink."))
    return found


@pytest.mark.parametrize("module", LAYERS)
def test_each_layer_imports_only_the_layers_below_it(module: str) -> None:
    above = set(LAYERS[LAYERS.index(module) :])
    if module == "link":
        above.add("wire")  # the link takes a packer; it does not make one
    assert _mavlink_imports(module) & above == set()
