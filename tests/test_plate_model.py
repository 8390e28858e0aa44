"""The benchmarks' plate model: still frames up to a rate, or a table measured in turns."""

import numpy as np

from starfusion.fusion.plate_model import (TURNS_POINT_SOURCES_BINNED, TURNS_TRAILS_BINNED, PlateModel, RateBin,
                                           modelled_observations)
from starfusion.strapdown import so3_log

NS = 1_000_000_000


def _rates_deg_s(log, t_true, exposure_s=0.5):
    imu = log.imu
    out = []
    for t in t_true:
        lo, hi = np.searchsorted(imu.t_ns, [t - int(exposure_s * 5e8), t + int(exposure_s * 5e8)])
        out.append(np.degrees(np.linalg.norm(imu.gyro_body_rad_s[lo:hi].mean(axis=0))))
    return np.array(out)


def _errors_arcsec(log, t_true, obs):
    from starfusion.fusion.plate_model import _slerp_R

    R = _slerp_R(t_true, log.truth.t_ns, log.truth.ecef_quat_wxyz_body) @ np.asarray(log.truth.metadata["body_R_cam"])
    return np.array([so3_log(Rt.T @ o.ecef_R_cam) * 206264.8 if o is not None else np.full(3, np.nan)
                     for Rt, o in zip(R, obs)])


def test_rate_bins_refuse_and_add_noise_as_measured(fusion_flight):
    log, t_true, _ = fusion_flight
    rates = _rates_deg_s(log, t_true)
    slow, turning = rates < 0.5, (rates >= 0.5) & (rates < 20.0)
    assert slow.sum() > 50 and turning.sum() > 30, (slow.sum(), turning.sum())  # the flight has both
    model = PlateModel(rate_bins=(RateBin(0.5, 1.0, (0.5, 0.5, 3.0)), RateBin(20.0, 0.5, (4.0, 4.0, 20.0))))
    obs = modelled_observations(log, t_true, np.random.default_rng(1), model)
    solved = np.array([o is not None for o in obs])
    assert solved[slow].all()
    assert not solved[rates >= 20.0].any()
    n = turning.sum()
    assert abs(solved[turning].mean() - 0.5) < 3.0 * np.sqrt(0.25 / n)  # binomial, 3 sigma
    err = _errors_arcsec(log, t_true, obs)
    for sel, sig in ((slow, (0.5, 0.5, 3.0)), (turning & solved, (4.0, 4.0, 20.0))):
        rms = np.sqrt(np.nanmean(err[sel] ** 2, axis=0))
        k = sel.sum()
        # an RMS of k Gaussian draws is within ~3/sqrt(2k) of sigma (relative), 3 sigma
        assert np.all(np.abs(rms / np.asarray(sig) - 1.0) < 3.0 / np.sqrt(2 * k) + 0.02), (rms, sig, k)
        cov = np.array([o.attitude_cov_cam_rad2 for o, s in zip(obs, sel) if s])
        assert np.allclose(np.sqrt(np.diagonal(cov, axis1=1, axis2=2)) * 206264.8, sig)


def test_still_model_is_unchanged_by_the_bins(fusion_flight):
    # the still model draws nothing extra: a flight's modelled frames are what they were
    log, t_true, obs = fusion_flight
    again = modelled_observations(log, t_true, np.random.default_rng(31), PlateModel())
    assert all((a is None) == (b is None) for a, b in zip(obs, again))
    assert all(np.array_equal(a.ecef_R_cam, b.ecef_R_cam) for a, b in zip(obs, again) if a is not None)
    assert PlateModel().at_rate(2.9) == (1.0, (0.25, 0.25, 1.6)) and PlateModel().at_rate(3.1)[0] == 0.0


def test_the_measured_tables_cover_turns():
    for model in (TURNS_TRAILS_BINNED, TURNS_POINT_SOURCES_BINNED):
        edges = [b.max_rate_deg_s for b in model.rate_bins]
        assert edges == sorted(edges) and edges[-1] >= 10.0
        assert all(0.0 <= b.solved_fraction <= 1.0 and min(b.sigma_cam_arcsec) > 0 for b in model.rate_bins)
    # trails solved keep the standard-rate turn's frames that point sources lose
    assert TURNS_TRAILS_BINNED.at_rate(4.0)[0] > TURNS_POINT_SOURCES_BINNED.at_rate(4.0)[0]
