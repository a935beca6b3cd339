"""Where `tiltlink run` spends its CPU while streaming: per thread, over the steady part of a run.

Runs the configuration `tiltlink bench` streams (tiltlink.bench.cost.measure_stream: the sim at the
given rate, MAVLink to a local UDP reader, Rerun to a file or off, --latency-out) for --seconds,
reads /proc/<pid>/task/*/schedstat (ns) after the warm-up and before the end, and prints the CPU % of one
core of the whole process and of each thread (rerun's Rust threads have names; Python threads are
matched by the order they start: main, sensor, rerun worker), plus the processing latency
percentiles from the probe. Several runs of each case are interleaved; medians are printed.

``--tree NAME=DIR`` (repeatable) runs the tiltlink found in DIR (a copy of the repository's
tiltlink/ with drivers/ linked inside it as tiltlink/drivers) instead of the installed one, so that
two versions of the code can be compared in the same session, runs interleaved. With
``--parallel`` the trees' runs of a case go at the same time, so that a busy shared machine
loads them alike; the ratio of each pair (tree / first tree) is printed with its median.

    python scripts/benchmarks/stream_cpu.py --rates 1000 3200 --rerun on off --runs 3 --seconds 30
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from tiltlink.bench.cost import process_cpu_s, udp_reader, write_stream_config


def _threads(pid: int) -> dict[int, tuple[str, float]]:
    """tid -> (name, CPU seconds) of every thread of pid (schedstat: nanoseconds, not 10 ms ticks)."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                on_cpu_ns = int(f.read().split()[0])
        except OSError:
            continue
        out[int(tid)] = (name, on_cpu_ns / 1e9)
    return out


def run_once(
    work: Path, rate_hz: float, rerun: bool, seconds: float, warmup_s: float, tree: Path | None = None, name: str = ""
) -> dict:
    tag = f"{name}{int(rate_hz)}_{'rerun' if rerun else 'norerun'}"
    with udp_reader() as (port, _):
        config = write_stream_config(work, tag, rate_hz, rerun, port, block_s=0.02, aligned=True)
        latency = work / f"latency_{tag}.npy"
        env = dict(os.environ)
        if tree is None:
            cmd = [str(Path(sys.executable).with_name("tiltlink"))]
        else:  # the tree's tiltlink first on the path, ahead of the editable install's finder
            env["PYTHONPATH"] = str(tree)
            cmd = [sys.executable, "-c", "import sys; from tiltlink.app.cli import main; sys.exit(main())"]
        cmd += ["run", "--config", str(config), "--duration", str(seconds), "--latency-out", str(latency)]
        # cwd: `python -c` puts the working directory first on sys.path; run from the repository, it
        # would import the repository's tiltlink whatever the tree.
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=work)
        try:
            time.sleep(warmup_s)
            t0, cpu0, th0 = time.monotonic(), process_cpu_s(proc.pid), _threads(proc.pid)
            time.sleep(max(0.5, seconds - warmup_s - 0.5))
            t1, cpu1, th1 = time.monotonic(), process_cpu_s(proc.pid), _threads(proc.pid)
            proc.wait()
        finally:
            if proc.returncode is None:
                proc.kill()
                proc.wait()
    wall = t1 - t0
    threads_cpu = sum(cpu - th0.get(tid, ("", 0.0))[1] for tid, (_, cpu) in th1.items())
    per_name: dict[str, float] = {}
    python_tids = sorted(t for t, (name, _) in th1.items() if name in ("tiltlink", "python", "python3"))
    labels = {tid: label for tid, label in zip(python_tids, ("main", "py-2", "py-3", "py-4", "py-5"))}
    for tid, (name, cpu) in th1.items():
        before = th0.get(tid, (name, 0.0))[1]
        label = labels.get(tid, name)
        per_name[label] = per_name.get(label, 0.0) + 100.0 * (cpu - before) / wall
    rows = np.load(latency)
    processing_ms = (rows[:, 1] - rows[:, 0]) / 1e6
    return {
        "cpu_pct": 100.0 * (cpu1 - cpu0) / wall,
        "cpu_ns_pct": 100.0 * threads_cpu / wall,  # the threads' schedstat sum: finer than the 10 ms ticks
        "threads": per_name,
        "p50_ms": float(np.percentile(processing_ms, 50)),
        "p99_ms": float(np.percentile(processing_ms, 99)),
        "returncode": proc.returncode,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", type=float, nargs="+", default=[1000.0, 3200.0])
    parser.add_argument("--rerun", nargs="+", choices=("on", "off"), default=["on", "off"])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--warmup", type=float, default=5.0)
    parser.add_argument("--tree", action="append", default=[], help="NAME=DIR: run the tiltlink in DIR")
    parser.add_argument("--parallel", action="store_true", help="run the trees' runs of a case at the same time")
    parser.add_argument("--json", type=Path, help="also write every run's figures here")
    args = parser.parse_args()
    trees: list[tuple[str, Path | None]] = [(t.split("=", 1)[0], Path(t.split("=", 1)[1])) for t in args.tree]
    trees = trees or [("installed", None)]
    cases = [(name, tree, rate, rr == "on") for rate in args.rates for rr in args.rerun for name, tree in trees]
    groups = [[c] for c in cases]
    if args.parallel:  # one group per case: every tree at once
        groups = [cases[i : i + len(trees)] for i in range(0, len(cases), len(trees))]

    def label(name: str, rate: float, on: bool) -> str:
        return f"{name + ': ' if len(trees) > 1 else ''}{rate:g} Hz, Rerun {'on' if on else 'off'}"

    results: dict[str, list[dict]] = {label(n, r, on): [] for n, _, r, on in cases}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.runs):
            for group in groups:
                out: dict[str, dict] = {}

                def one(case: tuple, out: dict[str, dict] = out) -> None:
                    name, tree, rate, on = case
                    out[label(name, rate, on)] = run_once(Path(tmp), rate, on, args.seconds, args.warmup, tree, name)

                workers = [threading.Thread(target=one, args=(case,)) for case in group]
                for w in workers:
                    w.start()
                for w in workers:
                    w.join()
                for key, res in out.items():
                    results[key].append(res)
                    print(
                        f"{key}: {res['cpu_pct']:.2f} % (threads {res['cpu_ns_pct']:.2f} %) p99 {res['p99_ms']:.3f} ms",
                        file=sys.stderr,
                        flush=True,
                    )
    for key, runs in results.items():
        cpu = [r["cpu_pct"] for r in runs]
        print(f"\n{key}: CPU median {statistics.median(cpu):.2f} % (runs {', '.join(f'{c:.2f}' for c in cpu)})")
        fine = [r["cpu_ns_pct"] for r in runs]
        runs_text = ", ".join(f"{c:.2f}" for c in fine)
        print(f"  threads' schedstat sum: median {statistics.median(fine):.2f} % (runs {runs_text})")
        p99 = [r["p99_ms"] for r in runs]
        p50 = [r["p50_ms"] for r in runs]
        print(f"  latency p50 median {statistics.median(p50):.3f} ms, p99 median {statistics.median(p99):.3f} ms")
        names = sorted({n for r in runs for n in r["threads"]})
        per = {n: statistics.median(r["threads"].get(n, 0.0) for r in runs) for n in names}
        for n, v in sorted(per.items(), key=lambda kv: -kv[1]):
            if v >= 0.01:
                print(f"  {n:24s} {v:6.2f} %")
    if args.parallel and len(trees) > 1:
        print("\nPaired runs (same time), CPU ratio to the first tree (schedstat sums):")
        for _, _, rate, on in cases[:: len(trees)]:
            first = results[label(trees[0][0], rate, on)]
            for name, _ in trees[1:]:
                ratios = [b["cpu_ns_pct"] / a["cpu_ns_pct"] for a, b in zip(first, results[label(name, rate, on)])]
                print(
                    f"  {label(name, rate, on)}: median {statistics.median(ratios):.3f} "
                    f"(runs {', '.join(f'{r:.3f}' for r in ratios)})"
                )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
