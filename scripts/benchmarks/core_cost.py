"""The numeric core's cost, this tree against a baseline revision: pipeline throughput, streaming blocks, the rates.

Each case runs in a child process per tree (the baseline from a temporary ``git worktree`` of
--base, put first on sys.path; tiltlink.drivers, whose sim makes the samples, is the installed
tree's in both), runs interleaved, median of --runs:

  blocks16384  Pipeline.process on the default sim's 1 M samples in blocks of 16384: ns per sample
  blocks4096   the same in blocks of 4096
  stream1k     the sim at 1 kHz in 20-sample blocks (a read per 50 Hz tick): us per block
  import       import tiltlink.pipeline and build a Pipeline: ms (a fresh interpreter each run)
  rates_jitter RateEstimator.update over 125 000 ticks, dt 20 ms +- 2 us (host-stamped samples): ms
  rates_scatter  the same at a uniform 20 ms with 10 % of ticks rejected at random: ms

    python scripts/benchmarks/core_cost.py --base dcf1278 --runs 5

It needs the editable install (``pip install -e .``): tiltlink.drivers comes from its mapping.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

CASE = r"""
import json, sys, time
sys.path.insert(0, {root!r})
case = {case!r}
if case == "import":
    start = time.perf_counter()
    from tiltlink.config import Config
    from tiltlink.pipeline import Pipeline
    Pipeline(Config(), 400.0)
    print(json.dumps((time.perf_counter() - start) * 1e3))
    raise SystemExit
import dataclasses
import numpy as np
from tiltlink.config import Config, RatesSettings
from tiltlink.drivers.sim import SimSensor
from tiltlink.pipeline import Pipeline
from tiltlink.rates import RateEstimator
from tiltlink.samples import SampleBlock

config = Config()
if case.startswith("blocks") or case == "stream1k":
    rate = 1000.0 if case == "stream1k" else config.sensor.sim.rate_hz
    sim = SimSensor(dataclasses.replace(config.sensor.sim, rate_hz=rate), realtime=False, clock_ns=lambda: 0)
    sim.open()
    n = 200_000 if case == "stream1k" else 1_000_000
    whole = sim.samples(0, n)
    size = {{"blocks16384": 16384, "blocks4096": 4096, "stream1k": 20}}[case]
    blocks = [
        SampleBlock(whole.t_mono_ns[i : i + size], whole.accel_raw[i : i + size],
                    range_low=whole.range_low, range_high=whole.range_high)
        for i in range(0, n, size)
    ]
    pipeline = Pipeline(config, sim.sample_rate_hz)
    start = time.perf_counter()
    for block in blocks:
        pipeline.process(block)
    wall = time.perf_counter() - start
    print(json.dumps(wall / n * 1e9 if case != "stream1k" else wall / len(blocks) * 1e6))
else:
    rng = np.random.default_rng(1)
    k = 125_000
    if case == "rates_jitter":
        dt = 0.02 + rng.integers(-2000, 2000, size=k) * 1e-9
    else:
        dt = np.full(k, 0.02)
    m = np.column_stack([np.sin(np.arange(k) * 1e-3), np.zeros(k), np.cos(np.arange(k) * 1e-3)])
    valid = rng.random(k) > 0.1
    estimator = RateEstimator(RatesSettings())
    start = time.perf_counter()
    for i in range(0, k, 2048):
        estimator.update(dt[i : i + 2048], m[i : i + 2048], valid[i : i + 2048])
    print(json.dumps((time.perf_counter() - start) * 1e3))
"""

CASES = {
    "blocks16384": "ns/sample",
    "blocks4096": "ns/sample",
    "stream1k": "us/block",
    "import": "ms",
    "rates_jitter": "ms",
    "rates_scatter": "ms",
}


def run(root: Path, case: str) -> float:
    code = CASE.format(root=str(root), case=case)
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=root)
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", default="dcf1278", help="baseline revision (default: dcf1278, before issue 7 work)")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--cases", nargs="*", default=list(CASES))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "-q", "--detach", str(base), args.base], check=True)
        try:
            results: dict[str, dict[str, list[float]]] = {c: {"base": [], "new": []} for c in args.cases}
            for _ in range(args.runs):
                for case in args.cases:
                    results[case]["base"].append(run(base, case))
                    results[case]["new"].append(run(REPO, case))
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], check=True)
    print(f"base {args.base} against this tree, median of {args.runs} interleaved runs")
    print(f"{'case':14s} {'unit':10s} {'base':>10s} {'new':>10s} {'new/base':>9s}")
    for case in args.cases:
        b, n = statistics.median(results[case]["base"]), statistics.median(results[case]["new"])
        print(f"{case:14s} {CASES[case]:10s} {b:10.1f} {n:10.1f} {n / b:9.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
