"""`tiltlink bench`: accuracy against two baselines, cost, and the filter design, in one report.

Accuracy (seeded sim scenarios; every estimator sees the same samples, scored at the same ticks
against the sim's truth):

* **tiltlink**: the pipeline, published (valid) ticks only;
* **baseline (a)**: raw per-sample tilt, ``ahrs.filters.Tilt`` on the eq. 8 normalised sample the
  tick is taken at; every tick published;
* **baseline (b)**: the obvious script: a 2nd-order 5 Hz Butterworth (``scipy.signal.butter`` +
  ``lfilter``, zero initial state) on the normalised samples, roll/pitch by atan2, published when
  the filtered |a| is within ±5 % of 1 g.

The error of a tick is the angle between the estimated and the true gravity direction (degrees),
which needs no convention for roll near pitch ±90° and no angle wrapping.

Filter configurations (issue 8): the same samples also go through the pipeline with each of
``CONFIGURATIONS`` (fixed 5 Hz, with lag compensation, tracked notches, adaptive cutoff), scored
the same way, with the lag (mean error along the motion), the chain's delay and the vibration it
removed (its delay-vs-attenuation point), and each one's throughput; the defaults should be the
best of those that keep the fixed filter's throughput (a target).

Cost: pipeline throughput in memory against ``ahrs.filters.Tilt`` on the same samples (medians of
repeated runs in the same process, as ratios); ``tiltlink replay`` wall time; ``tiltlink run`` as a
child process (CPU from its CPU-time clock over the steady part of the run, peak RSS from wait4,
read-to-MAVLink latency from the run's ``--latency-out`` probe); the filter design table.

matplotlib (Agg) and ahrs are imported here only, lazily: they are the ``bench`` extra.
"""

__all__: list[str] = []
