"""tiltlink bench: the --quick report's structure (never its timings), the baselines and the sim scenarios."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tiltlink.drivers.sim import SimSensor

from tiltlink.bench import baselines, filter_table, scenarios
from tiltlink.bench.plan import Plan
from tiltlink.config import Config, FilterSettings
from tiltlink.core import tilt
from tiltlink.core.design import butterworth_sos, group_delay_dc_s, group_delay_dc_sos_s

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SECTIONS = (
    "Targets",
    "Accuracy",
    "Throughput",
    "Replay",
    "Streaming",
    "Streaming on the serial path",
    "Streaming with a gyro (the fused path)",
    "Filter design",
    "Cross-check against the autopilot's attitude (real recordings)",
)


def _tables(markdown: str) -> list[list[list[str]]]:
    """Every pipe table: a list of rows (header first, the --- line dropped), each a list of cells."""
    tables, current = [], []
    for line in markdown.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= {"-", " "} for c in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    if current:
        tables.append(current)
    return tables


def _number(cell: str) -> float:
    return float(cell.replace(",", "").split()[0])


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench")
    exe = Path(sys.executable).with_name("tiltlink")
    done = subprocess.run(
        [str(exe), "bench", "--quick", "--out", str(out)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert "## Accuracy" in done.stdout and "wrote" in done.stdout  # each section's table is printed
    return out


def test_quick_report_has_every_section_and_plot(quick_report: Path) -> None:
    text = (quick_report / "report.md").read_text(encoding="utf-8")
    headings = re.findall(r"^## (.+)$", text, flags=re.M)
    assert headings == list(SECTIONS)
    assert "machine:" in text and "`tiltlink bench --quick`" in text
    images = re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", text)
    keys = [s.key for s in scenarios.scenarios(Plan.make(True))[0]]
    from tiltlink.bench.crosscheck_report import PX4_PLOT, shared_data_dir

    data = shared_data_dir()
    px4_plot = {PX4_PLOT} if data is not None and (data / "px4" / "sample.ulg").is_file() else set()
    expected = {f"accuracy_{k}.png" for k in keys} | {"cpu_vs_rate.png", "filter_delay_attenuation.png"}
    assert set(images) == expected | px4_plot
    for name in images:
        data = (quick_report / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5000, name


def test_quick_report_tables_parse(quick_report: Path) -> None:
    tables = _tables((quick_report / "report.md").read_text(encoding="utf-8"))
    for table in tables:
        assert all(len(row) == len(table[0]) for row in table), table[0]
    by_header = {tuple(t[0]): t[1:] for t in tables}

    targets = by_header[("target", "measured", "result")]
    assert len(targets) >= 10 and {row[2] for row in targets} <= {"met", "**not met**"}

    accuracy = by_header[("scenario", "estimator", "RMS °", "p95 °", "available %", "false accepts %")]
    keys = [s.key for s in scenarios.scenarios(Plan.make(True))[0]]
    assert [row[0] for row in accuracy] == [k for k in keys for _ in scenarios.ESTIMATORS]
    for row in accuracy:
        available = _number(row[4])
        assert 0 <= available <= 100
        if available == 0:  # the motion gate closes every tick of a steady 30 deg/s turn: nothing to score
            assert row[2:4] == ["n/a", "n/a"] and row[5] == "n/a" and row[1] == "tiltlink", row
            continue
        rms, p95, false_accepts = _number(row[2]), _number(row[3]), _number(row[5])
        assert rms >= 0 and p95 >= 0 and 0 <= false_accepts <= 100
    rows = {(r[0], r[1]): r for r in accuracy}
    # the property the whole project exists for: filtering beats raw per-sample tilt under vibration
    assert _number(rows["vibration_3g", "tiltlink"][2]) < _number(rows["vibration_3g", "ahrs Tilt (a)"][2])

    throughput = by_header[("what", "M samples/s")]
    assert all(_number(r[1]) > 0 for r in throughput)
    by_rate = next(rows for header, rows in by_header.items() if header[:2] == ("sensor Hz", "samples per tick"))
    assert [r[0] for r in by_rate] == ["400", "1000", "3200"] and [r[1] for r in by_rate] == ["8", "20", "64"]
    assert all(_number(c) > 0 for r in by_rate for c in r[2:])
    replay = by_header[("samples", "ticks", "median wall s", "runs s", "start-up s")]
    assert _number(replay[0][0]) == 100_000 and _number(replay[0][1]) > 0
    streaming = next(
        rows for header, rows in by_header.items() if header[:5] == ("rate Hz", "Rerun", "block s", "aligned", "CPU %")
    )
    assert {(r[0], r[1]) for r in streaming} == {("1000", "on"), ("1000", "off")}  # --quick: one rate
    for row in streaming:
        assert row[3] in ("yes", "no")
        assert all(_number(c) >= 0 for c in [row[2], *row[4:]])
    serial = next(rows for header, rows in by_header.items() if header[:3] == ("format", "rate Hz", "tiltlink %"))
    assert [(r[0], r[1]) for r in serial] == [("ascii", "1000")]  # --quick: one stream
    assert all(_number(c) > 0 for r in serial for c in (*r[2:6], r[7]))  # each process ran and used the CPU
    assert all(re.fullmatch(r"\d+\.\d\d – \d+\.\d\d", c) for r in serial for c in (r[6], r[8]))  # per-round ranges
    serial_targets = [t for t in targets if t[0].startswith("serial ascii 1000 Hz: CPU ≤")]
    assert len(serial_targets) == 2 and all(re.search(r"\(rounds \d+\.\d\d – ", t[1]) for t in serial_targets)
    fused = next(rows for header, rows in by_header.items() if header[:3] == ("source", "rate Hz", "accel-only %"))
    assert [(r[0], r[1]) for r in fused] == [("serial ascii", "1000")]  # --quick: one stream, Rerun off
    assert all(_number(c) > 0 for r in fused for c in r[2:6])  # accel-only, gyro unused, fused: ran; the ratio
    assert all(re.fullmatch(r"\d+\.\d\d – \d+\.\d\d", r[6]) for r in fused)  # the per-round ratios' range
    assert any(t[0].endswith("fused CPU ≤ 1.20 × accel-only, Rerun off") for t in targets)
    filters = [t[1:] for t in tables if tuple(t[0][:3]) == ("order", "cutoff Hz", "delay ms")]
    assert len(filters) == 2
    assert all(_number(r[2]) > 0 for t in filters for r in t)  # group delay is positive for every design


def test_ahrs_baseline_convention_on_known_attitudes() -> None:
    roll = np.radians([0.0, 10.0, 120.0, -30.0, 179.0, -90.0])
    pitch = np.radians([0.0, 20.0, -40.0, 60.0, 5.0, 10.0])
    m = tilt.gravity_from_roll_pitch(roll, pitch)
    np.testing.assert_allclose(baselines.ahrs_gravity(m * 1.3), m, atol=1e-12)  # scale does not matter


def test_script_baseline_gate_and_angles() -> None:
    fs = 400.0
    m = np.tile(tilt.gravity_from_roll_pitch(np.radians(30.0), np.radians(-20.0)), (4000, 1))
    m[2000:] *= 1.06  # outside the ±5 % gate
    g, published = baselines.script_baseline(m, fs, np.array([1999, 3999]))
    np.testing.assert_allclose(g[0], m[0], atol=1e-9)
    assert published.tolist() == [True, False]


def test_angle_between_directions() -> None:
    a = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    b = np.array([[0.0, 0.0, 2.0], [0.0, np.sin(0.01), np.cos(0.01)], [-1.0, 0.0, 0.0]])
    np.testing.assert_allclose(scenarios.angle_deg(a, b), [0.0, np.degrees(0.01), 180.0], atol=1e-12)


def test_filter_table_delay_matches_the_pipelines_for_low_orders() -> None:
    for order in (1, 2, 4):
        settings = FilterSettings(cutoff_hz=5.0, order=order)
        sos = butterworth_sos(settings, 400.0)
        assert group_delay_dc_sos_s(sos, 400.0) == pytest.approx(group_delay_dc_s(settings, 400.0), rel=1e-6)
    rows = filter_table.filter_table(400.0)
    assert {(r.order, r.cutoff_hz) for r in rows} == {
        (o, c) for o in filter_table.FILTER_ORDERS for c in filter_table.FILTER_CUTOFFS_HZ
    }
    row = next(r for r in rows if (r.order, r.cutoff_hz) == (2, 5.0))
    assert row.delay_ms == pytest.approx(45.0, abs=0.1) and row.lag_deg[30.0] == pytest.approx(30 * row.delay_ms / 1e3)


def _sim(**changes: object) -> SimSensor:
    sim = SimSensor(dataclasses.replace(Config().sensor.sim, **changes), realtime=False, clock_ns=lambda: 0)
    sim.open()
    return sim


@pytest.mark.parametrize(("axis", "column"), [("x", 0), ("y", 1)])
def test_sim_rotate_profile_turns_at_a_constant_rate(axis: str, column: int) -> None:
    sim = _sim(profile="rotate", rotation_axis=axis, rotation_deg_s=(30.0, 30.0))
    t = np.linspace(0.0, 30.0, 301)
    rate = np.degrees(sim.truth_rate_frd(t))
    np.testing.assert_allclose(np.abs(rate[:, column]), 30.0, atol=1e-9)
    np.testing.assert_allclose(np.delete(rate, column, axis=1), 0.0, atol=1e-9)
    g = sim.truth_gravity_tilt(t)
    assert g[:, 2].min() < -0.999  # upside-down on the way round


def test_sim_static_profile_holds_and_jumps() -> None:
    sim = _sim(profile="static", hold_s=(1.0, 2.0))
    t = np.arange(0.0, 40.0, 0.01)
    assert sim.in_hold(t).all()
    g = sim.truth_gravity_tilt(t)
    moves = np.flatnonzero(np.linalg.norm(np.diff(g, axis=0), axis=1) > 1e-9)
    assert len(moves) >= 15  # a jump to a new pose after each hold, nothing in between
    assert np.all(sim.time_in_segment_s(t[moves + 1]) < 0.011)
    assert g[:, 2].min() < -0.99  # upside-down is among the poses


def test_sim_push_directions() -> None:
    t = np.arange(0.0, 120.0, 0.01)
    horizontal = _sim(ext_accel_direction="horizontal", ext_accel_g=(0.3, 0.3)).external_accel_world(t)
    assert np.abs(horizontal[:, 2]).max() == 0 and np.linalg.norm(horizontal, axis=1).max() == pytest.approx(0.3)
    anywhere = _sim(ext_accel_direction="any", ext_accel_g=(0.3, 0.3), ext_accel_s=(6.0, 8.0)).external_accel_world(t)
    assert np.linalg.norm(anywhere, axis=1).max() == pytest.approx(0.3)
    # the default keeps its draws: the same episodes as before these options existed
    default = _sim().external_accel_world(t)
    assert np.abs(default[:, 2]).max() > 2 * np.linalg.norm(default[:, :2], axis=1).max()


def test_bench_dependencies_load_only_when_benchmarking() -> None:
    code = (
        "import sys, tiltlink.app.cli, tiltlink.app.run, tiltlink.bench; "
        "assert not {'matplotlib', 'ahrs'} & set(sys.modules), sorted({'matplotlib', 'ahrs'} & set(sys.modules))"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(sys.executable).parent)


def test_missing_bench_extra_is_one_line_and_exit_2(tmp_path: Path) -> None:
    # A Python whose path hides ahrs: a sitecustomize that blocks the import finder for it.
    (tmp_path / "sitecustomize.py").write_text(
        "import sys\n"
        "class _Hide:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'ahrs':\n"
        "            raise ModuleNotFoundError(name)\n"
        "sys.meta_path.insert(0, _Hide())\n",
        encoding="utf-8",
    )
    exe = Path(sys.executable).with_name("tiltlink")
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        [str(exe), "bench", "--quick", "--out", str(tmp_path / "out")], capture_output=True, text=True, env=env
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "tiltlink: error: bench needs the bench extra (ahrs not installed): pip install 'tiltlink[bench]'"
    ]
    assert not (tmp_path / "out").exists()


def test_no_bench_module_is_over_about_400_lines() -> None:
    """Issue 17's layout: the bench split by job (running the parts, the markdown, the plots, the plan ...)."""
    import tiltlink.bench

    folder = Path(tiltlink.bench.__file__).parent
    sizes = {p.name: len(p.read_text(encoding="utf-8").splitlines()) for p in folder.glob("*.py")}
    assert {name: n for name, n in sizes.items() if n > 420} == {}
