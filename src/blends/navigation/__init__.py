"""Navigation core: Earth model, mechanization, error-state filters and smoothers.

The compiled kernels are declared with :func:`blends.kernels.kernel`, which chooses
between their ahead-of-time build and numba's JIT and keys both caches by the sources.
"""
