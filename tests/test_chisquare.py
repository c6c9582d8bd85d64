"""The chi-square quantiles and tail probabilities against scipy.stats.chi2."""

import numpy as np
import pytest
from scipy.stats import chi2

from blends.chisquare import chi2_ppf, chi2_sf

DOFS = [1, 2, 3, 4, 5, 9, 30, 151, 3000, 27000]


@pytest.mark.parametrize("dof", DOFS)
def test_quantiles_match_scipy(dof):
    p = np.array([1e-6, 0.005, 0.025, 0.5, 0.975, 0.995, 0.9999, 1 - 1e-9])
    np.testing.assert_allclose(chi2_ppf(p, dof), chi2.ppf(p, dof), rtol=1e-8)


@pytest.mark.parametrize("dof", DOFS)
def test_survival_matches_scipy(dof):
    x = np.array([0.0, 1e-3, 0.5, 1.0, 0.5 * dof, dof, 1.2 * dof, dof + 10 * np.sqrt(dof)])
    np.testing.assert_allclose(chi2_sf(x, dof), chi2.sf(x, dof), rtol=1e-9, atol=1e-13)


def test_broadcasting_edges_and_bad_input():
    q = chi2_ppf([[0.01, 0.99]], [[3], [6]])
    assert q.shape == (2, 2)
    np.testing.assert_allclose(q, chi2.ppf([[0.01, 0.99]], [[3], [6]]), rtol=1e-9)
    np.testing.assert_array_equal(chi2_ppf([0.0, 1.0], 3), [0.0, np.inf])
    assert chi2_ppf(0.5, np.array(4)).shape == ()
    with pytest.raises(ValueError, match="positive integers"):
        chi2_ppf(0.5, 2.5)
    with pytest.raises(ValueError, match="positive integers"):
        chi2_sf(1.0, 0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        chi2_ppf(1.5, 3)


def test_remembered_quantiles_are_the_computed_ones_and_never_shared():
    from blends.chisquare import _ppf

    first = chi2_ppf([0.025, 0.975], 27000)
    expected = _ppf(np.array([0.025, 0.975]), np.array([27000, 27000]))
    np.testing.assert_array_equal(first, expected)
    first[:] = -1.0  # a caller editing its result must not edit the next caller's
    np.testing.assert_array_equal(chi2_ppf([0.025, 0.975], 27000), expected)
    np.testing.assert_array_equal(chi2_ppf([0.975, 0.025], 27000), expected[::-1])
