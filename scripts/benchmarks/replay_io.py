"""The I/O of `tiltlink replay` on a large CSV: the input parse and the output writing, this tree against a baseline.

Writes the sim CSV that tiltlink.bench.cost.measure_replay plays (1 M samples by default, same
generator, same "%.6f" text) and times, runs interleaved, median of --runs:

  parse   CsvSensor over the whole file, unpaced, as replay reads it
  write   replay's output writing (_write_csv) of that file's ticks, the pipeline's work done beforehand
  replay  `tiltlink replay IN --out OUT` as a child process, start-up included

once with this tree's drivers/csv_file.py and tiltlink/app/replay.py ("new") and once with the two
files as they are at --base REV ("base"); everything else is this tree's code in both. The base
replay runs through a small launcher that puts the base modules in place before the CLI is
imported; "new" is timed both through the same launcher and as the installed console script.
The parsed samples (bit for bit) and the output files (byte for byte) of base and new must be identical.

    python scripts/benchmarks/replay_io.py --runs 5
    python scripts/benchmarks/replay_io.py --base 236d298 --samples 200000
"""

from __future__ import annotations

import argparse
import dataclasses
import filecmp
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

from tiltlink.samples import BlockResult, SampleBlock

REPO = Path(__file__).resolve().parents[2]
FILES = {"tiltlink.drivers.csv_file": "drivers/csv_file.py", "tiltlink.app.replay": "tiltlink/app/replay.py"}

LAUNCHER = """\
import importlib.util, sys
for name, path in {modules!r}.items():
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
from tiltlink.app.cli import main
sys.exit(main(sys.argv[1:]))
"""


def write_input(path: Path, samples: int) -> None:
    """The CSV of tiltlink.bench.cost.measure_replay."""
    from tiltlink.drivers.sim import SimSensor

    from tiltlink.config import Config

    sim = SimSensor(Config().sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.samples(0, samples)
    data = np.column_stack([block.t_mono_ns / 1e9, block.accel_raw])
    with open(path, "w", encoding="utf-8") as f:
        f.write("time_s,x,y,z\n")
        np.savetxt(f, data, fmt=("%.6f", "%.6f", "%.6f", "%.6f"), delimiter=",")


def load(name: str, path: Path) -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def parse(csv_module: types.ModuleType, path: Path) -> tuple[float, list, float]:
    from tiltlink.config import Config

    settings = dataclasses.replace(Config().sensor.csv, path=str(path))
    start = time.perf_counter()
    sensor = csv_module.CsvSensor(settings, realtime=False)
    blocks = []
    with sensor:
        while not sensor.exhausted:
            blocks.append(sensor.read(0.0))
    return time.perf_counter() - start, blocks, sensor.sample_rate_hz


class _Replayed:
    """Stands in for the Pipeline: hands back ticks computed beforehand, block by block."""

    def __init__(self, results: list) -> None:
        self._results = iter(results)

    def process(self, block: SampleBlock) -> BlockResult:
        return next(self._results)


def write(replay_module: types.ModuleType, results: list, out: Path) -> float:
    partial = out.with_name(out.name + ".partial")
    blocks = [r.block for r in results]
    start = time.perf_counter()
    replay_module._write_csv(_Replayed(results), blocks, partial, out, 0, [])
    return time.perf_counter() - start


def _same_block(a: SampleBlock, b: SampleBlock) -> bool:
    bits = np.int64
    return np.array_equal(a.t_mono_ns, b.t_mono_ns) and np.array_equal(a.accel_raw.view(bits), b.accel_raw.view(bits))


def wall(argv: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(argv, check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="HEAD", help="git revision of the baseline csv_file.py and replay.py")
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--work", type=Path, help="folder for the files (default: a temporary one)")
    args = parser.parse_args()

    from tiltlink.config import Config
    from tiltlink.core.pipeline import Pipeline

    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        base_dir = work / "base"
        base_dir.mkdir(exist_ok=True)
        base_files = {}
        for name, rel in FILES.items():
            text = subprocess.run(
                ["git", "-C", str(REPO), "show", f"{args.base}:{rel}"], check=True, capture_output=True, text=True
            ).stdout
            base_files[name] = base_dir / Path(rel).name
            base_files[name].write_text(text, encoding="utf-8")
        new_files = {name: REPO / rel for name, rel in FILES.items()}
        launchers = {}
        for label, files in (("base", base_files), ("new", new_files)):
            launchers[label] = work / f"launch_{label}.py"
            launchers[label].write_text(LAUNCHER.format(modules={k: str(v) for k, v in files.items()}))

        csv_in = work / f"replay_{args.samples}.csv"
        write_input(csv_in, args.samples)
        print(f"input {csv_in.stat().st_size / 1e6:.1f} MB, {args.samples} samples; base = {args.base}")

        modules = {
            label: tuple(load(f"_{label}_{name.rsplit('.', 1)[1]}", path) for name, path in files.items())
            for label, files in (("base", base_files), ("new", new_files))
        }
        _, blocks, rate_hz = parse(modules["new"][0], csv_in)
        pipeline = Pipeline(Config(), rate_hz)
        results = [pipeline.process(b) for b in blocks]

        times: dict[str, list[float]] = {}
        outputs = {}
        for _ in range(args.runs):
            for label, (csv_module, replay_module) in modules.items():
                took, got, _ = parse(csv_module, csv_in)
                times.setdefault(f"parse {label}", []).append(took)
                assert len(got) == len(blocks) and all(_same_block(a, b) for a, b in zip(got, blocks)), (
                    f"{label}: parsed samples differ"
                )
                outputs[f"write {label}"] = work / f"write_{label}.csv"
                times.setdefault(f"write {label}", []).append(write(replay_module, results, outputs[f"write {label}"]))
            for i, (label, argv) in enumerate(
                (
                    ("base", [sys.executable, str(launchers["base"])]),
                    ("new", [sys.executable, str(launchers["new"])]),
                    ("new, console script", [str(Path(sys.executable).with_name("tiltlink"))]),
                )
            ):
                outputs[f"replay {label}"] = work / f"replay_out_{i}.csv"
                times.setdefault(f"replay {label}", []).append(
                    wall([*argv, "replay", str(csv_in), "--out", str(outputs[f"replay {label}"])])
                )
        for kind in ("write", "replay"):
            pair = [v for k, v in outputs.items() if k.startswith(kind)]
            assert all(filecmp.cmp(pair[0], p, shallow=False) for p in pair), f"{kind}: output files differ"
        print(f"outputs identical (write: {outputs['write new'].stat().st_size / 1e6:.1f} MB)")
        for key, values in times.items():
            print(f"{key:28s} median {statistics.median(values):6.3f} s   runs {' '.join(f'{v:.3f}' for v in values)}")
        for kind in ("parse", "write", "replay"):
            base = statistics.median(times[f"{kind} base"])
            new = statistics.median(times[f"{kind} new"])
            print(f"{kind}: base/new = {base / new:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
