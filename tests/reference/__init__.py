"""Reference implementations, never used at run time: what the compiled kernel must reproduce.

``reference.pipeline.Pipeline`` is the numpy general path of the pipeline before the kernel (the
plain-float paths removed), with filterpy's KalmanFilter for the rates and scipy.signal's filters;
``reference.motion_gate`` is the motion gate (docs/design.md §3).
"""
