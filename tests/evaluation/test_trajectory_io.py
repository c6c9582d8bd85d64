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
