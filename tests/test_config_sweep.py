"""Every setting, systematically: a wrong type or an extreme value is a one-line ConfigError naming the
file and the key — or, when the value is accepted, the sim pipeline runs on it without an exception.

This is the "bad input" half of issue 5 as a sweep rather than a list: it found a negative sim seed,
a 1e12 Hz sim rate, 2**40 motors, a 1e-12 Hz cutoff and a 1e-12 Hz output rate that all passed
validation and then crashed (ValueError, LinAlgError, OverflowError) or hung.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from tiltlink.drivers import create_driver

from tiltlink.config import Config, ConfigError, load_config
from tiltlink.core.pipeline import Pipeline
from tiltlink.mavlink.output import MavlinkOutput


def leaves(cls: type, path: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from leaves(tp, (*path, f.name))
        else:
            yield (*path, f.name), tp


LEAVES = list(leaves(Config))


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value + '"'
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return repr(value)


def write_config(tmp_path: Path, path: tuple[str, ...], value: Any) -> Path:
    section, key = ".".join(path[:-1]), path[-1]
    file = tmp_path / "sweep.toml"
    file.write_text(f"[{section}]\n{key} = {toml_value(value)}\n", encoding="utf-8")
    return file


def wrong_type(tp: Any) -> Any:
    if typing.get_origin(tp) is tuple:
        return "not a list"
    return {bool: 1, int: "1", float: "1.0", str: 1}[tp]


def key_text(path: tuple[str, ...]) -> str:
    """How errors spell a key: "[sensor].sim.rate_hz"."""
    return f"[{path[0]}]." + ".".join(path[1:])


@pytest.mark.parametrize(("path", "tp"), LEAVES, ids=[".".join(p) for p, _ in LEAVES])
def test_a_wrong_type_names_the_file_and_the_key(tmp_path: Path, path: tuple[str, ...], tp: Any) -> None:
    file = write_config(tmp_path, path, wrong_type(tp))
    with pytest.raises(ConfigError) as caught:
        load_config(file)
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith(f"{file}: {key_text(path)}"), message
    assert "must be" in message


FLOAT_EXTREMES = [-1e300, -1e12, -1.0, 0.0, 5e-324, 1e-300, 1e-12, 1e12, 1e300]  # issue 16: 5e-324 and 1e300 crashed
INT_EXTREMES = [-(2**63), -(2**40), -1, 0, 1, 2**40, 2**64]


def extremes(tp: Any) -> list[Any]:
    if tp is float:
        return FLOAT_EXTREMES
    if tp is int:
        return INT_EXTREMES
    args = typing.get_args(tp) if typing.get_origin(tp) is tuple else ()
    if args and all(a is float for a in args):
        return [[v] * len(args) for v in FLOAT_EXTREMES]
    return []


NUMERIC = [(p, tp) for p, tp in LEAVES if extremes(tp)]


def run_briefly(config: Config) -> None:
    """What `tiltlink run` builds from a config, on the sim: driver, rate check, pipeline, MAVLink."""
    if config.sensor.driver == "sim":
        driver = create_driver(config, realtime=False)
        driver.open()
        try:
            config.check_sample_rate(driver.sample_rate_hz)
            pipeline = Pipeline(config, driver.sample_rate_hz)
            for _ in range(3):
                pipeline.process(driver.read(0.5))
        finally:
            driver.close()
    settings = dataclasses.replace(config.mavlink, connect="udpout:127.0.0.1:9")  # discard port
    with MavlinkOutput(settings) as link:
        link.send_heartbeat(critical=False)


@pytest.mark.parametrize(("path", "tp"), NUMERIC, ids=[".".join(p) for p, _ in NUMERIC])
def test_extreme_values_are_refused_by_name_or_run(tmp_path: Path, path: tuple[str, ...], tp: Any) -> None:
    for value in extremes(tp):
        file = write_config(tmp_path, path, value)
        try:
            config = load_config(file)
        except ConfigError as exc:
            message = str(exc)
            assert "\n" not in message and message.startswith(f"{file}: "), message
            # the key and what is allowed (a range, a limit, or the other setting it must fit)
            assert path[-1] in message and ("must" in message or "allowed" in message), message
            continue
        try:
            run_briefly(config)
        except ConfigError as exc:  # refused once the sample rate is known (cutoff vs Nyquist etc.)
            message = str(exc)  # names the setting it conflicts with (cutoff_hz vs the sensor's Nyquist, ...)
            assert "\n" not in message and "must" in message, message


STRINGS = [(p, tp) for p, tp in LEAVES if tp is str]


@pytest.mark.parametrize(("path", "tp"), STRINGS, ids=[".".join(p) for p, _ in STRINGS])
def test_a_control_character_in_any_string_names_the_file_and_the_key(
    tmp_path: Path, path: tuple[str, ...], tp: Any
) -> None:
    """Issue 16: a NUL in a path or in [rerun] bind passed validation and crashed run (ValueError, TypeError)."""
    for escaped, code in (("\\u0000", "U+0000"), ("\\n", "U+000A"), ("\\u001b", "U+001B")):
        file = write_config(tmp_path, path, f"a{escaped}b")
        with pytest.raises(ConfigError) as caught:
            load_config(file)
        assert str(caught.value) == (
            f"{file}: {key_text(path)}: must not contain control characters ({code} at character 2)"
        ), caught.value
