"""The estimator's core (pure, no I/O): the compiled kernel (the C files, bound as ``_kernel``), the pipeline, the tilt
math, filter design, the tracked filter's decisions and the vibration analysis."""

__all__: list[str] = []
