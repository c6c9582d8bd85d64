"""Chi-square quantile and survival function from scipy.special.

The same values as ``scipy.stats.chi2.ppf`` and ``.sf``; importing scipy.stats costs a
second of every command's start, and the filters, the verdict and the input checks all
need these two.
"""

from __future__ import annotations

import numpy as np
from scipy.special import gammaincc, gammaincinv


def chi2_ppf(probability, dof) -> np.ndarray:
    """x with P(X <= x) = probability for X chi-square with ``dof`` degrees of freedom."""
    return 2.0 * gammaincinv(np.asarray(dof, dtype=float) / 2.0, probability)


def chi2_sf(x, dof) -> np.ndarray:
    """P(X > x) for X chi-square with ``dof`` degrees of freedom."""
    return gammaincc(np.asarray(dof, dtype=float) / 2.0, np.asarray(x, dtype=float) / 2.0)
