"""The numpy/filterpy estimator the compiled kernel replaced: the test reference, never used at run time.

reference.pipeline.Pipeline is the numpy general path of the pipeline before the kernel (the
plain-float paths removed), with filterpy's KalmanFilter for the rates and scipy.signal's filters.
"""
