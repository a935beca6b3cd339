"""Property-based fuzzing of the config (issue 16): any TOML a user could write is loaded or refused
in one line naming the file (exit 2); an accepted one runs (`tiltlink run`, `tiltlink replay`) and
exits 0 or 2, never with a traceback.

Every key (tests/test_config_sweep.LEAVES) with every TOML type: booleans, integers up to 2**70 and
10**400, floats from 5e-324 to 1.8e308 (TOML has no NaN here: tomllib would give it, the config
refuses it), strings with NUL, other control characters, unicode and 5000 characters, lists, nested
lists and tables; plus unknown keys and sections. A second strategy perturbs the defaults (scaled by
10**k, negated, zeroed, swapped for a neighbour's type) so that many examples pass validation and
reach the pipeline, MAVLink and Rerun.

CI runs a reduced number of examples (derandomized, so the same ones every time); ``pytest -m long``
the full size.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import typing
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from test_config_sweep import LEAVES

from tiltlink.app.cli import main
from tiltlink.config import Config, ConfigError, load_config

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

DEFAULTS = Config()

EXTREME_FLOATS = [5e-324, -5e-324, 1e-300, 1e-12, 1e12, 1e300, -1e300, 1.7976931348623157e308, -0.0, 0.0]
EXTREME_INTS = [0, -1, 1, 2**31, 2**63 - 1, -(2**63), 2**64, 10**400, -(10**400)]
NASTY_TEXT = ["", "\x00", "a\x00b", "\n", "\t", "\x1b[2J", "\x7f", "\u2028", "é", "航空", "\U0001f680", "a" * 5000, "/"]

scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from(EXTREME_INTS),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from(EXTREME_FLOATS),
    st.text(max_size=12),
    st.sampled_from(NASTY_TEXT),
)
any_value = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)


def _default(path: tuple[str, ...]) -> Any:
    value: Any = DEFAULTS
    for name in path:
        value = getattr(value, name)
    return value


def _plain(value: Any) -> Any:
    """A settings value as TOML data (tuples as lists)."""
    return [_plain(v) for v in value] if isinstance(value, tuple) else value


@st.composite
def near_default(draw: st.DrawFn, path: tuple[str, ...], tp: Any) -> Any:
    """The default, perturbed: scaled by a power of ten, negated, zeroed, an extreme or another type."""
    default = _plain(_default(path))
    if isinstance(default, bool):
        return draw(st.sampled_from([not default, default, 0, "true"]))
    if isinstance(default, (int, float)):
        k = draw(st.integers(min_value=-320, max_value=310))
        options = [default, -default, 0, type(default)(default * 10.0**k) if abs(k) < 300 else default]
        options += [d for d in EXTREME_FLOATS + EXTREME_INTS[:7] if not isinstance(default, int) or isinstance(d, int)]
        return draw(st.sampled_from(options))
    if isinstance(default, str):
        return draw(st.sampled_from([default, default + "\x00", "", default * 3, default.upper(), "航空"]))
    if isinstance(default, list):
        flat = draw(st.lists(near_default(path, float), min_size=len(default), max_size=len(default)))  # type: ignore[arg-type]
        if typing.get_args(tp) and typing.get_origin(typing.get_args(tp)[0]) is tuple:  # a 3x3 matrix
            return [list(row) for row in draw(st.permutations(default))]
        return flat if draw(st.booleans()) else default[:-1]
    return default


@st.composite
def config_data(draw: st.DrawFn, plausible: bool) -> dict[str, Any]:
    """A nested dict of TOML data: a few keys set, each to a fuzzed value."""
    data: dict[str, Any] = {}
    chosen = draw(st.lists(st.sampled_from(LEAVES), min_size=1, max_size=6, unique_by=lambda leaf: leaf[0]))
    for path, tp in chosen:
        value = draw(near_default(path, tp) if plausible else st.one_of(any_value, near_default(path, tp)))
        table = data
        for name in path[:-1]:
            table = table.setdefault(name, {})
        table[path[-1]] = value
    if not plausible and draw(st.integers(0, 9)) == 0:  # an unknown key, or a section that is not a table
        data[draw(st.sampled_from(["filter", "nonsense", "mavlink"]))] = draw(any_value)
    return data


def _quoted(text: str) -> str:
    """A TOML basic string: JSON escapes the C0 controls, quotes and backslashes as TOML does; DEL too."""
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(value: Any) -> str:
    """TOML for a value: strings escaped as TOML basic strings, tables inline (tomlkit is 30x slower)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return _quoted(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return "{" + ", ".join(f"{_quoted(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"


def _toml(data: dict[str, Any]) -> str:
    return "".join(f"{_quoted(k)} = {_toml_value(v)}\n" for k, v in data.items())


def _check_refusal(path: Path, exc: ConfigError) -> None:
    message = str(exc)
    assert "\n" not in message and "\r" not in message, message
    assert message.startswith(f"{path}: "), message
    assert len(message) < 1200, message  # values are quoted cut short


def _load_or_refuse(path: Path, text: str) -> Config | None:
    path.write_text(text, encoding="utf-8")
    try:
        config = load_config(path)
    except ConfigError as exc:
        _check_refusal(path, exc)
        event("refused at load")
        return None
    event("accepted at load")
    return config


FUZZ_SETTINGS = {"deadline": None, "database": None, "suppress_health_check": list(HealthCheck)}


def _load_examples(plausible: bool, tmp_path_factory: pytest.TempPathFactory) -> Any:
    path = tmp_path_factory.mktemp("fuzz") / "tiltlink.toml"

    @given(data=config_data(plausible))
    def check(data: dict[str, Any]) -> None:
        text = _toml(data)
        assert tomllib.loads(text) == data  # the fuzz writes what it means
        _load_or_refuse(path, text)

    return check


def test_fuzzed_configs_load_or_are_refused_in_one_line(tmp_path_factory: pytest.TempPathFactory) -> None:
    for plausible in (False, True):
        settings(max_examples=120, derandomize=True, **FUZZ_SETTINGS)(_load_examples(plausible, tmp_path_factory))()


@pytest.mark.long
def test_fuzzed_configs_load_or_are_refused_in_one_line_full_size(tmp_path_factory: pytest.TempPathFactory) -> None:
    for plausible in (False, True):
        settings(max_examples=20_000, **FUZZ_SETTINGS)(_load_examples(plausible, tmp_path_factory))()


# ----------------------------------------------------------------------------- run and replay

_SAFE = {  # what a run may not touch on a shared machine: real devices, fixed ports, files outside tmp
    ("sensor", "driver"): None,  # set per example: sim or csv
    ("sensor", "csv", "path"): "in.csv",
    ("rerun", "sink"): None,  # off or file (live would bind a fixed port)
    ("rerun", "dir"): "logs",
    ("rerun", "path"): "",
    ("mavlink", "connect"): "udpout:127.0.0.1:9",  # the discard port
    ("mavlink", "signing_key"): "",
    ("mavlink", "signing_key_file"): "",
}


def _make_safe(data: dict[str, Any], driver: str, sink: str) -> dict[str, Any]:
    for path, value in _SAFE.items():
        value = {("sensor", "driver"): driver, ("rerun", "sink"): sink}.get(path, value)
        table = data
        for name in path[:-1]:
            existing = table.get(name)
            if not isinstance(existing, dict):
                existing = table[name] = {}
            table = existing
        table[path[-1]] = value
    return data


def _write_csv(path: Path, rate_hz: float, n: int) -> None:
    t = np.arange(n) / rate_hz
    rng = np.random.default_rng(16)
    accel = np.array([1.502, 1.497, 1.813]) + 0.01 * rng.standard_normal((n, 3))
    np.savetxt(path, np.column_stack([t, accel]), delimiter=",", header="time_s,x,y,z", comments="", fmt="%.9g")


def _run_examples(tmp_path_factory: pytest.TempPathFactory, outcomes: dict[str, int]) -> Any:
    @given(
        data=config_data(plausible=True),
        command=st.sampled_from(["run-sim", "run-csv", "replay"]),
        sink=st.sampled_from(["off", "file"]),
        rate_hz=st.sampled_from([100.0, 400.0, 1000.0]),
    )
    def check(data: dict[str, Any], command: str, sink: str, rate_hz: float) -> None:
        folder = tmp_path_factory.mktemp("fuzzrun")
        _write_csv(folder / "in.csv", rate_hz, 300)
        data = _make_safe(data, "csv" if command == "run-csv" else "sim", sink)
        config = folder / "tiltlink.toml"
        config.write_text(_toml(data), encoding="utf-8")
        if command == "replay":
            argv = ["replay", str(folder / "in.csv"), "--out", str(folder / "out.csv"), "--config", str(config)]
        else:
            argv = ["run", "--config", str(config), "--duration", "0.3"]
        cwd = os.getcwd()
        os.chdir(
            folder
        )  # relative paths of the config ([rerun] dir, [sensor.csv] path) are inside the example's folder
        try:
            code = main(argv)
        finally:
            os.chdir(cwd)
        assert code in (0, 2), (code, argv)
        outcome = f"{command} exit {code}"
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
        event(outcome)

    return check


def _assert_some_ran(outcomes: dict[str, int]) -> None:
    assert sum(n for k, n in outcomes.items() if k.endswith("exit 0")) > 0, outcomes  # the fuzz reached the pipeline


def test_fuzzed_configs_run_and_replay_exit_0_or_2(
    tmp_path_factory: pytest.TempPathFactory, capsys: pytest.CaptureFixture[str]
) -> None:
    outcomes: dict[str, int] = {}
    settings(max_examples=12, derandomize=True, **FUZZ_SETTINGS)(_run_examples(tmp_path_factory, outcomes))()
    _assert_some_ran(outcomes)
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.long
def test_fuzzed_configs_run_and_replay_exit_0_or_2_full_size(
    tmp_path_factory: pytest.TempPathFactory, capsys: pytest.CaptureFixture[str]
) -> None:
    outcomes: dict[str, int] = {}
    settings(max_examples=600, **FUZZ_SETTINGS)(_run_examples(tmp_path_factory, outcomes))()
    _assert_some_ran(outcomes)
    assert "Traceback" not in capsys.readouterr().err
    print(outcomes)


def test_the_leaves_cover_every_setting() -> None:
    assert len(LEAVES) == len({p for p, _ in LEAVES}) > 130
    assert all(dataclasses.is_dataclass(_default(p[:-1])) for p, _ in LEAVES)
