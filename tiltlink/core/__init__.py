"""The estimator's core: the compiled kernel (kernel.c, bound as ``_kernel``), filter design, tracking decisions."""
