"""Trajectory CSV written at given times (resampled in blocks)."""

import numpy as np

from blends.navigation.records import Trajectory


def test_writing_at_given_times_resamples_in_blocks(tmp_path, monkeypatch):
    import blends.evaluation.trajectory_io as tio

    monkeypatch.setattr(tio, "RESAMPLE_BLOCK", 7)  # several blocks on a short trajectory
    k = 30
    t = 100.0 + np.arange(k) * 0.2
    x = np.zeros((k, 16))
    x[:, 0], x[:, 1], x[:, 2] = 0.5, 0.6, 100.0 + np.arange(k)
    x[:, 6] = 1.0
    P = np.tile(np.eye(15), (k, 1, 1))
    tr = Trajectory("ekf", t, x, P)
    times = np.arange(99.0, 107.0, 0.05)  # starts before and ends after the trajectory
    path = tio.write_trajectory_csv(tmp_path / "ekf.csv", tr, (0.5, 0.6, 100.0), times)
    cols = tio.read_trajectory_csv(path)
    inside = times[(times >= t[0]) & (times <= t[-1])]
    np.testing.assert_allclose(cols["t"], inside)
    np.testing.assert_allclose(cols["alt"], 100.0 + (inside - 100.0) / 0.2, atol=1e-4)


def test_compiled_row_formatting_matches_python_byte_for_byte():
    import blends.evaluation.trajectory_io as tio

    rng = np.random.default_rng(7)
    n = 400
    t = 1.6e9 + np.cumsum(rng.uniform(0.004, 0.006, n))
    t[:3] = (0.1, 1e-7, 3.0)  # repr switches to exponent form below 1e-4
    body = rng.normal(size=(n, 15)) * 10.0 ** rng.integers(-9, 5, size=(n, 15))
    # Short binary fractions, and values within an ulp of half a last decimal of each
    # column, where a rounding that is not exact picks the wrong digit.
    for j, d in enumerate(tio.DECIMALS):
        body[:100, j] = (rng.integers(0, 10**5, 100) + 0.5) / 2.0 ** rng.integers(0, 3, 100)
        body[100:150, j] = (rng.integers(0, 10**5, 50) * 2 + 1) / 2.0 ** (d + 1) / 5.0 ** d
    body[150] = -0.0
    body[151] = -4e-11  # rounds to zero, keeps the sign as Python does
    body[152] = 1e-320
    body[153, :3] = (np.nan, np.inf, -np.inf)
    body[154] = rng.uniform(-180, 180, 15)
    expected = tio._format_rows_python(t, body)
    assert tio._format_rows(t, body) == expected
    assert b"-0.0000000000" in expected and b"nan, inf, -inf" in expected
    huge = body.copy()
    huge[5, 4] = 3e13  # beyond exact rounding in the kernel: the block falls back
    assert tio._format_rows(t, huge) == tio._format_rows_python(t, huge)


def test_gnss_error_columns_written_read_and_resampled(tmp_path):
    """With the GNSS error states the CSV carries b and its sigma after the contract
    columns (the header otherwise unchanged), also when written at given times."""
    import blends.evaluation.trajectory_io as tio
    from blends.navigation import gnss_error

    k = 10
    t = 5.0 + np.arange(k) * 0.2
    x = np.zeros((k, 19))
    x[:, 0], x[:, 1], x[:, 2] = 0.5, 0.6, 100.0
    x[:, 6] = 1.0
    x[:, 16:19] = np.column_stack([np.arange(k) * 0.1, -np.ones(k), np.full(k, 2.5)])
    P = np.tile(np.diag(np.r_[np.ones(15), [4.0, 4.0, 9.0]]), (k, 1, 1))
    tr = gnss_error.navigation_part(Trajectory("tfs", t, x, P))
    assert tr.x.shape == (k, 16) and tr.P.shape == (k, 15, 15)
    cols = tio.read_trajectory_csv(tio.write_trajectory_csv(tmp_path / "tfs.csv", tr,
                                                            (0.5, 0.6, 100.0)))
    assert tuple(cols) == tio.COLUMNS + tio.GNSS_ERROR_COLUMNS
    np.testing.assert_allclose(cols["gnss_error_n"], np.arange(k) * 0.1, atol=1e-4)
    np.testing.assert_allclose(cols["sigma_gnss_error_d"], 3.0)
    mid = tio.read_trajectory_csv(tio.write_trajectory_csv(tmp_path / "mid.csv", tr,
                                                           (0.5, 0.6, 100.0), t[:2] + 0.1))
    np.testing.assert_allclose(mid["gnss_error_n"], [0.05, 0.15], atol=1e-4)
    plain = Trajectory("ekf", t, x[:, :16], P[:, :15, :15])
    assert tuple(tio.read_trajectory_csv(tio.write_trajectory_csv(
        tmp_path / "ekf.csv", plain, (0.5, 0.6, 100.0)))) == tio.COLUMNS
