"""How long each part of `tiltlink bench` runs: the full plan and --quick's."""

from __future__ import annotations

from dataclasses import dataclass

# serial_stream's fused-cost variants with Rerun off, what the target needs (its names: importing them would cycle)
_FUSED_RERUN_OFF = ("accel-only", 'gyro sent, use = "off"', "fused")


@dataclass(frozen=True)
class Plan:
    """How long each part runs. ``quick``: a structure check for CI, not figures to quote."""

    quick: bool
    scale_s: float  # accuracy scenario length multiplier
    throughput_samples: int
    throughput_repeats: int
    replay_samples: int
    replay_repeats: int
    stream_s: float
    stream_warmup_s: float
    stream_rates_hz: tuple[float, ...]
    stream_block_variants: tuple[tuple[float, float, bool], ...]  # (rate Hz, [sensor] block_s, align_reads), Rerun on
    serial_cases: tuple[tuple[str, float], ...] = ()  # (bridge format, rate Hz) on a pty, against the paced script
    serial_s: float = 15.0  # each serial round's measured window, after start-up and warm-up
    serial_rounds: int = 7  # tiltlink, tiltlink + Rerun and the paced script side by side, this many times
    serial_warmup_s: float = 4.0  # once ATTITUDE flows from every process of a round, before CPU is measured
    # The fused path's cost: (source, rate Hz), source "ascii" | "binary" (serial on a pty) or "sim";
    # each the variants of serial_stream.FUSED_VARIANTS named here, fused_s each, fused_rounds rounds
    fused_cases: tuple[tuple[str, float], ...] = ()
    fused_variants: tuple[str, ...] = ()
    fused_s: float = 20.0  # each fused-cost run's measured window, after start-up and serial_warmup_s
    fused_rounds: int = 5  # the variants side by side, this many times; the target is the median paired ratio

    @classmethod
    def make(cls, quick: bool) -> Plan:
        if quick:
            serial_quick = (("ascii", 1000.0),)
            quick_run = (True, 0.1, 1_000_000, 3, 100_000, 1, 3.0, 1.0, (1000.0,), (), serial_quick, 1.0, 2, 0.5)
            return cls(
                *quick_run, fused_cases=serial_quick, fused_variants=_FUSED_RERUN_OFF, fused_s=1.0, fused_rounds=1
            )
        variants = ((1000.0, 0.01, False), (3200.0, 0.01, False))  # the loop before aligned reads: 100 wake-ups/s
        serial = tuple((fmt, rate) for fmt in ("ascii", "binary") for rate in (1000.0, 3200.0))
        fused = (("ascii", 1000.0), ("binary", 1000.0), ("sim", 1000.0))
        full_run = (False, 1.0, 10_000_000, 5, 1_000_000, 3, 60.0, 5.0, (400.0, 1000.0, 3200.0), variants, serial)
        return cls(*full_run, fused_cases=fused, fused_variants=_FUSED_RERUN_OFF)


__all__ = ["Plan"]
