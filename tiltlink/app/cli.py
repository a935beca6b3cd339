"""Command line (docs/design.md §7): argument parsing and wiring only.

Exit codes: 0 done, 1 a runtime failure (sensor or link could not be used, the Rerun log folder of
``run`` cannot be written: the config is valid, the disk is not), 2 a usage, config or input error
(a path given on the command line that cannot be read or written included), 130 interrupted (Ctrl-C).
A user's mistake is one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import stat
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO, cast

from tiltlink import __version__
from tiltlink.config import check_connect_target, check_regular_file, load_config, replace
from tiltlink.errors import ConfigError, DriverError, InputError, OutputError

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130  # 130 = 128 + SIGINT, as a shell reports it
LOG_LEVELS = ("debug", "info", "warning", "error")
log = logging.getLogger("tiltlink")


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0 seconds: {text!r}")
    return value


def _add_common(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """The logging flags, accepted before the command and after it (``tiltlink run -v``); the last one wins.

    After the command their default is SUPPRESS, so ``tiltlink -v run`` is not undone by the subcommand's default.
    """
    default: dict[str, object] = {"default": "info"} if top else {"default": argparse.SUPPRESS}
    group = parser.add_argument_group("logging")
    group.add_argument(
        "-v", "--verbose", dest="log_level", action="store_const", const="debug", help="debug logging", **default
    )
    group.add_argument(
        "-q",
        "--quiet",
        dest="log_level",
        action="store_const",
        const="warning",
        help="warnings and errors only",
        **default,
    )
    group.add_argument(
        "--log-level", dest="log_level", choices=LOG_LEVELS, help="logging level (default: info)", **default
    )


class _SubParser(argparse.ArgumentParser):
    """Every subcommand's parser: takes the logging flags too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _add_common(self, top=False)


COMMANDS = ("run", "replay", "watch", "calibrate", "bench", "sensors")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``tiltlink`` parser; with ``command``, the other commands' arguments only where they cost no import.

    calibrate's arguments come from tiltlink.app.calibrate (numpy fits, scipy): only for
    ``calibrate`` or for no command known yet (None).
    """
    parser = argparse.ArgumentParser(
        prog="tiltlink",
        description="Full-range tilt from an extra MEMS accelerometer, sent over MAVLink and logged to Rerun.",
    )
    parser.add_argument("--version", action="version", version=f"tiltlink {__version__}")
    _add_common(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_SubParser)

    run = sub.add_parser("run", help="the companion process (defaults: sim sensor, udpout:127.0.0.1:14550, logs/)")
    run.add_argument("--config", metavar="FILE", help="TOML config (default: the embedded defaults)")
    run.add_argument("--connect", metavar="CONN", help="pymavlink connection string, overrides [mavlink] connect")
    run.add_argument("--duration", metavar="S", type=_positive_seconds, help="stop after S seconds")
    run.add_argument("--latency-out", metavar="FILE.npy", help=argparse.SUPPRESS)  # tiltlink bench only

    replay = sub.add_parser("replay", help="run the pipeline over a recording (CSV or .rrd), as fast as possible")
    replay.add_argument("input", metavar="INPUT", help="input CSV (time_s,x,y,z[,temp_c]) or a tiltlink .rrd")
    replay.add_argument("--out", metavar="OUT.csv", required=True, help="output CSV, one row per output tick")
    replay.add_argument("--config", metavar="FILE", help="TOML config (default: the embedded defaults)")
    replay.add_argument(
        "--rrd", metavar="NEW.rrd", help="also write a Rerun recording: raw samples, new and recorded estimates"
    )

    watch = sub.add_parser("watch", help="ground-station view of the tiltlink components on a link (MAVSDK)")
    watch.add_argument(
        "--connect", metavar="CONN", default="udpin:0.0.0.0:14550", help="where to listen (default: %(default)s)"
    )
    watch.add_argument("--once", action="store_true", help="print one snapshot and exit (1: no tiltlink heard)")
    watch.add_argument("--timeout", metavar="S", type=_positive_seconds, default=5.0, help="--once waits at most S s")
    watch.add_argument("--rerun", action="store_true", help="also serve what is received to a Rerun viewer (live)")

    calibrate = sub.add_parser(
        "calibrate", help="fit the calibration (sweep, three, poses, level, temperature) from a CSV or --live"
    )
    if command in (None, "calibrate"):
        from tiltlink.app.calibrate import add_arguments as add_calibrate_arguments

        add_calibrate_arguments(calibrate)
    bench = sub.add_parser("bench", help="accuracy against two baselines, throughput, streaming cost; writes report.md")
    bench.add_argument(
        "--quick",
        action="store_true",
        help="short scenarios and runs (under a minute, for CI); with --broad: a short cost run",
    )
    bench.add_argument("--out", metavar="DIR", default="bench", help="folder for report.md and plots (default: bench)")
    bench.add_argument("--broad", metavar="DIR", help="only the BROAD recordings of DIR (*.hdf5), beside the script")
    sensors = sub.add_parser("sensors", help="list the serial ports, IIO accelerometers and I2C chips found here")
    sensors.add_argument("--root", metavar="DIR", default="/", help="device root (default: /)")
    sensors.add_argument("--no-probe", action="store_true", help="do not read id registers on the I2C buses")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The ``tiltlink`` command. Ctrl-C ends it with one line and status 130, never a traceback."""
    try:
        return _main(sys.argv[1:] if argv is None else list(argv))
    except KeyboardInterrupt:
        # Whatever was being written is closed by now (``with`` blocks); replay and calibrate --live
        # say what they kept before this reaches here.
        _error("interrupted", prefix="")
        return EXIT_INTERRUPTED


def _main(argv: list[str]) -> int:
    # The command is the first word that names one (the logging flags before it take no such value).
    parser = build_parser(next((word for word in argv if word in COMMANDS), None))
    if not argv:  # a first try: the list of commands, not only "COMMAND is required"
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    args = parser.parse_args(argv)
    _setup_logging(args.log_level)
    try:
        if args.command == "run":
            return _run(args)
        if args.command == "replay":
            return _replay(args)
        if args.command == "watch":
            return _watch(args)
        if args.command == "calibrate":
            from tiltlink.app.calibrate import command as calibrate_command

            return calibrate_command(args)
        if args.command == "bench":
            return _bench(args)
        if args.command == "sensors":
            from tiltlink.app.sensors import discover, format_report

            if not Path(args.root).is_dir():
                raise ConfigError(f"--root {args.root}: no such folder")
            sys.stdout.write(format_report(discover(args.root, probe_i2c=not args.no_probe)))
            return EXIT_OK
    except (ConfigError, InputError) as exc:
        _error(str(exc))
        return EXIT_USAGE
    except (DriverError, OutputError) as exc:
        _error(str(exc))
        return EXIT_FAILURE
    raise AssertionError(f"unhandled command {args.command}")  # argparse only allows the ones above


_HANDLER_NAME = "tiltlink-stderr"  # the handler _setup_logging installs (none when embedded)


class _TerminalHandler(logging.StreamHandler):
    """On a terminal: clear the live status line before a log line, so the two never collide."""

    def format(self, record: logging.LogRecord) -> str:
        return "\r\x1b[K" + super().format(record)


def _setup_logging(level_name: str) -> None:
    level = getattr(logging, level_name.upper())
    root = logging.getLogger()
    if root.handlers:  # embedded (tests, another program): leave its logging alone
        root.setLevel(level)
        return
    if sys.stderr.isatty():
        handler: logging.Handler = _TerminalHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
    else:  # a service: journald adds its own timestamps, but a plain log file needs them
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.set_name(_HANDLER_NAME)  # so that `run` finds it to route through its console writer
    root.addHandler(handler)
    root.setLevel(level)


def _error(message: str, prefix: str = "error: ") -> None:
    sys.stderr.write(f"tiltlink: {prefix}{message}\n")


def _run(args: argparse.Namespace) -> int:
    from tiltlink.app.run import run

    config = load_config(args.config)
    if args.connect is not None:
        try:
            config = replace(config, mavlink={"connect": args.connect})
            check_connect_target("[mavlink].connect", args.connect)
        except ConfigError as exc:
            raise ConfigError(f"--connect: {exc}") from None
    if args.latency_out is not None and not Path(args.latency_out).resolve().parent.is_dir():
        raise ConfigError(f"--latency-out {args.latency_out}: no such folder")
    stop = threading.Event()
    with _stop_on_signals(stop), _console() as status:
        run(
            config,
            duration_s=args.duration,
            stop=stop,
            status=status,
            config_path=args.config,
            latency_out=args.latency_out,
        )
    return EXIT_OK


@contextlib.contextmanager
def _console() -> Iterator[TextIO]:
    """stderr for the loop's log lines and status line through a ConsoleWriter, so a paused terminal or an
    unread pipe never stalls the output (at exit it waits up to 2 s for a reader, then goes)."""
    from tiltlink.app.console import ConsoleWriter

    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # stderr replaced in-process (embedded): write to it directly
        yield sys.stderr
        return
    sys.stderr.flush()
    console = ConsoleWriter(fd)
    handler = next((h for h in logging.getLogger().handlers if h.name == _HANDLER_NAME), None)
    if handler is not None:
        handler.setStream(cast(TextIO, console))
    try:
        yield cast(TextIO, console)
    finally:
        if handler is not None:
            handler.setStream(sys.stderr)
        console.close()


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM/SIGHUP set ``stop`` so the main loop ends and closes its outputs (the .rrd footer too).

    SIGHUP is what a closed terminal or SSH session sends: by default it kills the process on the
    spot, so it is a clean stop here like SIGTERM.

    The previous handlers are put back afterwards, except a default SIGTERM or SIGHUP: one that
    arrives while the process is already shutting down (systemd stopping a run that has just
    finished) must not kill it on its way out; it then only sets ``stop`` again.
    """

    def on_signal(signum: int, _frame: object) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            if not (s in (signal.SIGTERM, signal.SIGHUP) and handler in (signal.SIG_DFL, None)):
                signal.signal(s, handler)


def _bench(args: argparse.Namespace) -> int:
    from tiltlink.bench.report import bench, missing_extra

    missing = missing_extra(("h5py", "matplotlib") if args.broad is not None else ("ahrs", "matplotlib"))
    if missing:
        _error(f"bench needs the bench extra ({', '.join(missing)} not installed): pip install 'tiltlink[bench]'")
        return EXIT_USAGE
    if args.broad is not None:
        from tiltlink.bench.broad_report import bench_broad

        bench_broad(args.broad, args.out, quick=args.quick, stream=sys.stdout)
        return EXIT_OK
    try:
        Path(args.out).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: cannot create the folder: {exc.strerror}") from None
    bench(args.out, quick=args.quick, stream=sys.stdout)
    return EXIT_OK


def _watch(args: argparse.Namespace) -> int:
    from tiltlink.app.watch import watch

    stop = threading.Event()
    with _stop_on_signals(stop):
        return watch(args.connect, once=args.once, timeout_s=args.timeout, rerun=args.rerun, out=sys.stdout, stop=stop)


def _replay(args: argparse.Namespace) -> int:
    from tiltlink.app.replay import ReplayInterrupted, replay

    config = load_config(args.config)
    # A regular file, or a pipe a recording streams through (mkfifo, a shell's <(...); Ctrl-C stops a
    # read that waits on it). A folder or a device is refused before anything is opened.
    if os.path.lexists(args.input) and not stat.S_ISFIFO(os.stat(args.input).st_mode):
        try:
            check_regular_file(args.input, args.input)
        except ConfigError as exc:
            raise InputError(str(exc)) from None
    out = "stdout" if args.out == "-" else args.out
    try:
        counters = replay(config, args.input, args.out, rrd_out=args.rrd)
    except ReplayInterrupted as stopped:
        c = stopped.counters
        log.warning("interrupted: %s has the first %d rows (%d samples read)", out, stopped.rows, c.samples)
        raise
    except ConfigError as exc:  # the config does not fit the recording's sample rate
        raise ConfigError(f"{args.config}: {exc}" if args.config is not None else str(exc)) from None
    log.info(
        "%s: %d samples -> %d ticks (%d valid, rejected %s) -> %s",
        args.input,
        counters.samples,
        counters.ticks,
        counters.valid,
        dict(counters.rejected) or "none",
        out,
    )
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = [
    "COMMANDS",
    "EXIT_FAILURE",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_USAGE",
    "LOG_LEVELS",
    "build_parser",
    "main",
]
