"""The distribution: drivers/ ships as tiltlink.drivers, the entry point exists, the API is pinned."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "setup.py", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for name in ("tiltlink", "drivers"):  # no compiled kernel from an in-place build: the wheel builds its own
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.o"))
    out = tmp_path_factory.mktemp("dist")
    done = subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(out), str(src)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    (path,) = out.glob("tiltlink-*.whl")
    return zipfile.ZipFile(path)


def test_wheel_maps_drivers_to_tiltlink_drivers(wheel):
    names = set(wheel.namelist())
    for module in ("base.py", "sim.py", "csv_file.py", "__init__.py"):
        assert f"tiltlink/drivers/{module}" in names
    assert not any(n.startswith("drivers/") for n in names)
    assert "tiltlink/core/tilt.py" in names and "tiltlink/core/pipeline.py" in names


def test_wheel_holds_every_module_of_the_checkout(wheel):
    """A subpackage missing from pyproject's [tool.setuptools] packages would be left out of the wheel silently."""
    names = set(wheel.namelist())
    modules = [p.relative_to(ROOT).as_posix() for p in (ROOT / "tiltlink").rglob("*.py")]
    modules += ["tiltlink/drivers/" + p.name for p in (ROOT / "drivers").glob("*.py")]
    missing = sorted(m for m in modules if m not in names)
    assert not missing, missing


def test_wheel_carries_the_compiled_kernel_and_its_source(wheel):
    names = set(wheel.namelist())
    assert any(re.fullmatch(r"tiltlink/core/_kernel\..*\.so", n) for n in names), sorted(names)
    sources = {p.relative_to(ROOT).as_posix() for p in (ROOT / "tiltlink" / "core").glob("*.[ch]")}
    assert {"tiltlink/core/kernel.h", "tiltlink/core/pipeline.c"} <= sources
    assert sources <= names  # an sdist rebuilds it from these


def test_wheel_declares_the_dependencies_and_entry_point(wheel):
    (meta,) = [n for n in wheel.namelist() if n.endswith(".dist-info/METADATA")]
    text = wheel.read(meta).decode()
    for dep in ("pymavlink", "mavsdk", "numpy", "scipy", "filterpy", "pyserial", "rerun-sdk"):
        assert f"Requires-Dist: {dep}" in text
    assert "Requires-Python: >=3.10" in text
    assert "License-Expression: MIT" in text and "License-File: LICENSE" in text
    (licence,) = [n for n in wheel.namelist() if n.endswith(".dist-info/licenses/LICENSE")]
    assert wheel.read(licence).decode().startswith("MIT License\n\nCopyright (c) 2026 the tiltlink authors")
    (entry,) = [n for n in wheel.namelist() if n.endswith(".dist-info/entry_points.txt")]
    assert "tiltlink = tiltlink.app.cli:main" in wheel.read(entry).decode()


def test_installed_package_has_its_drivers():
    import tiltlink.drivers
    from tiltlink.drivers.base import Driver
    from tiltlink.drivers.sim import SimSensor

    assert issubclass(SimSensor, Driver)
    assert Path(tiltlink.drivers.__file__).name == "__init__.py"


def _runtime_modules() -> list[tuple[str, str]]:
    """(package path such as "core/pipeline.py" or "drivers/sim.py", source) of every runtime module."""
    found = [(str(p.relative_to(ROOT / "tiltlink")), p) for p in (ROOT / "tiltlink").rglob("*.py")]
    found += [("drivers/" + p.name, p) for p in (ROOT / "drivers").glob("*.py")]
    return [(name, p.read_text(encoding="utf-8")) for name, p in sorted(found)]


def _imports(text: str, module: str) -> bool:
    return re.search(rf"^\s*(import|from) {re.escape(module)}\b", text, flags=re.M) is not None


def test_each_library_is_imported_on_its_own_side_only():
    """pymavlink in tiltlink/mavlink/ (and the bench's paced script, the baseline a user would write), MAVSDK in
    `tiltlink watch`, rerun in tiltlink/rerun/; no print() for diagnostics anywhere."""
    for name, text in _runtime_modules():
        if not (name.startswith("mavlink/") or name == "bench/paced_script.py"):
            assert not _imports(text, "pymavlink"), name
        if name != "app/watch.py":
            assert not _imports(text, "mavsdk"), name
        if not name.startswith("rerun/"):
            assert not _imports(text, "rerun"), name
        code = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
        if name != "bench/paced_script.py":
            assert not re.search(r"(?<![\w.])print\(", code), name


def test_dependencies_point_inward():
    """The core and the calibration depend on nothing outside them but the shared values; drivers depend on the
    core's values, never on the applications, the MAVLink or the Rerun side."""
    outer = ("tiltlink.app", "tiltlink.mavlink", "tiltlink.rerun", "tiltlink.bench")
    for name, text in _runtime_modules():
        if name.startswith(("core/", "calibration/", "drivers/")) or name in ("samples.py", "errors.py"):
            for side in outer:
                assert not _imports(text, side), f"{name} imports {side}"
        if name.startswith(("core/", "calibration/")):
            assert not _imports(text, "tiltlink.drivers"), name


def test_no_module_imports_another_modules_private_names():
    """A name with a leading underscore is its module's own: no runtime module or script imports one."""
    import ast

    scripts = [
        (str(p.relative_to(ROOT)), p.read_text(encoding="utf-8")) for p in sorted((ROOT / "scripts").rglob("*.py"))
    ]
    for name, text in _runtime_modules() + scripts:
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("tiltlink"):
                private = [a.name for a in node.names if a.name.startswith("_") and not a.name.endswith("__")]
                assert not private, f"{name} imports {', '.join(private)} from {node.module}"
