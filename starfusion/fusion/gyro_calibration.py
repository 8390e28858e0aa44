"""Gyro scale factor and axis misalignment from the stars (in flight, no turntable).

Two solved frames bracket an interval; their plate attitudes give the camera's
inertial rotation over it to arcseconds, and the integrated gyro gives the same
rotation with its bias and scale/axis errors. Model, gyro measurement
w_meas = (I + S) w + b with S symmetric (3 scale factors, 3 symmetric axis
terms); the antisymmetric part of a gyro's axis error is a rotation of the
gyro triad, which to the stars is the same as a camera-mount rotation, so it is
estimated as the mount ``m`` here (and left to the graph's mount state).

For one interval, with r = Log(dR_gyro^T dR_plate) in body axes at its end,

    r = -dR^T sum_k P_k (b + S w_k) dt_k  +  R_bc0 (I - dC^T) m  + noise

(P_k: gyro rotation from the interval's start to the end of segment k; dC: the
plate rotation in camera axes). The bias is piecewise linear in time (knots
every ``knot_s``, random-walk prior between knots), S and m constant; all
intervals so far are solved jointly by least squares. Causal: the online
estimator applies the estimate as it goes, the smoother the final one.

A 200 deg turn without stars with a consumer MEMS gyro's 0.5 % scale factor
turns the attitude by 1 deg, which refuses every plate attitude after it
(measured: 120 s of refusals, 30-70 km of online error, tuning seed 8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starfusion.timeutil import NS_PER_S
from scipy.linalg import cho_factor, cho_solve, solve_triangular

from starfusion import earth
from starfusion.strapdown import _cumulative_product, so3_exp, so3_log

_PARAM_INDEX = ([0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2])  # (s_x, s_y, s_z, m_xy, m_xz, m_yz) in S
MAX_KNOTS = 600
MAX_INTERVAL_S = 300.0  # longer gaps: the bias is not linear over them and the ARW swamps the scale


@dataclass(frozen=True)
class GyroScaleEstimate:
    """S (w_meas = (I + S) w + b) and its 1-sigma, parameters (s_x, s_y, s_z, m_xy, m_xz, m_yz)."""

    S: np.ndarray
    sigma: np.ndarray
    mount_rad: np.ndarray  # the gyro-to-camera rotation the stars see (mount + the gyro's antisymmetric axis error)
    intervals: int
    cov: np.ndarray | None = None  # the 6 parameters' covariance (``sigma`` its diagonal's roots)

    def correct(self, w_rad_s: np.ndarray) -> np.ndarray:
        """The rate with S removed (bias left in; first order: (I + S)^-1 ~ I - S, S < 1 % leaves < 1e-4 of it)."""
        return np.asarray(w_rad_s) - np.asarray(w_rad_s) @ self.S.T

    @property
    def params(self) -> np.ndarray:
        """(s_x, s_y, s_z, m_xy, m_xz, m_yz), the order of ``sigma``."""
        return self.S[_PARAM_INDEX]

    @property
    def residual_scale_error(self) -> float:
        """RMS size of what is left of S (for the IMU noise model)."""
        return float(np.sqrt(np.sum(self.sigma**2)))


def sym_from_params(theta: np.ndarray) -> np.ndarray:
    sx, sy, sz, mxy, mxz, myz = theta
    return np.array([[sx, mxy, mxz], [mxy, sy, myz], [mxz, myz, sz]])


def _omega_matrix(w: np.ndarray) -> np.ndarray:
    """(n, 3, 6): S(theta) w = Omega(w) theta."""
    n = len(w)
    out = np.zeros((n, 3, 6))
    out[:, 0, 0], out[:, 1, 1], out[:, 2, 2] = w[:, 0], w[:, 1], w[:, 2]
    out[:, 0, 3], out[:, 1, 3] = w[:, 1], w[:, 0]
    out[:, 0, 4], out[:, 2, 4] = w[:, 2], w[:, 0]
    out[:, 1, 5], out[:, 2, 5] = w[:, 2], w[:, 1]
    return out


def integrate_interval(t_ns: np.ndarray, gyro: np.ndarray, t0_ns: int, t1_ns: int, bias: np.ndarray, S: np.ndarray,
                       rate_regressor: np.ndarray | None = None):
    """(dR, sum P_k dt, sum P_k Omega_k dt) of the gyro, corrected by (bias, S), over [t0, t1].

    Pieces between samples take the rate interpolated at their midpoint (as the preintegration does).
    rate_regressor: a noise-free rate for Omega (else the gyro's own): the gyro's noise is in
    the residual too, and a regressor that shares it fits S to the noise (errors in variables).
    """
    lo = int(np.searchsorted(t_ns, t0_ns, side="right"))
    hi = int(np.searchsorted(t_ns, t1_ns, side="left"))
    edges = np.concatenate(([t0_ns], t_ns[lo:hi], [t1_ns])).astype(np.int64)
    edges = edges[np.r_[True, np.diff(edges) > 0]]
    mid = 0.5 * (edges[:-1] + edges[1:])
    dt = np.diff(edges) / NS_PER_S
    # only the samples around the interval: np.interp converts whole arrays, O(flight) per call
    near = slice(max(lo - 1, 0), min(hi + 1, len(t_ns)))
    w = np.stack([np.interp(mid, t_ns[near], gyro[near, i]) for i in range(3)], axis=1)
    w = w - bias
    w = w - w @ S.T
    P = _cumulative_product(so3_exp(w * dt[:, None]))
    sum_P = np.einsum("kij,k->ij", P, dt)
    w_reg = w if rate_regressor is None else np.broadcast_to(rate_regressor, w.shape)
    sum_PO = np.einsum("kij,kjl,k->il", P, _omega_matrix(w_reg), dt)
    return P[-1], sum_P, sum_PO


class GyroScaleCalibrator:
    """Accumulates plate-to-plate intervals and solves for (S, m, bias knots) by least squares."""

    def __init__(self, t_ns: np.ndarray, gyro_rad_s: np.ndarray, body_R_cam_nominal: np.ndarray, *,
                 scale_sigma: float, axis_sigma_rad: float, mount_sigma_rad: float, turn_on_sigma_rad_s: float,
                 bias_rw_rad_s_rt_s: float, gyro_noise_rad_s_rt_hz: float, frame_time_sigma_s: float,
                 attitude_floor_rad: float, knot_s: float = 60.0):
        self.t, self.w = np.asarray(t_ns, dtype=np.int64), np.asarray(gyro_rad_s, dtype=np.float64)
        self.R_bc0 = np.asarray(body_R_cam_nominal, dtype=np.float64)
        self.t_start = int(self.t[0])
        # the normal matrix is dense (9 + 3 per knot): past MAX_KNOTS the knots spread out, so a
        # log of days does not take gigabytes and minutes per solve (10 h at 60 s: 1809 unknowns)
        span_ns = int(self.t[-1]) - self.t_start
        self.knot_ns = max(int(knot_s * NS_PER_S), -(-span_ns // MAX_KNOTS))
        knot_s = self.knot_ns / NS_PER_S
        n_knots = int(span_ns // self.knot_ns) + 2
        self.n = 9 + 3 * n_knots
        self.N = np.zeros((self.n, self.n))
        self.rhs = np.zeros(self.n)
        prior = np.r_[np.full(3, scale_sigma), np.full(3, axis_sigma_rad / math.sqrt(2.0)),
                      np.full(3, math.hypot(mount_sigma_rad, axis_sigma_rad / math.sqrt(2.0)))]
        self.N[np.arange(9), np.arange(9)] = 1.0 / prior**2
        self.N[9:12, 9:12] += np.eye(3) / turn_on_sigma_rad_s**2
        w_knot = 1.0 / (bias_rw_rad_s_rt_s**2 * knot_s)
        for j in range(n_knots - 1):
            a, b = 9 + 3 * j, 12 + 3 * j
            self.N[a:a + 3, a:a + 3] += w_knot * np.eye(3)
            self.N[b:b + 3, b:b + 3] += w_knot * np.eye(3)
            self.N[a:a + 3, b:b + 3] -= w_knot * np.eye(3)
            self.N[b:b + 3, a:a + 3] -= w_knot * np.eye(3)
        self.arw2 = gyro_noise_rad_s_rt_hz**2
        self.ts2 = frame_time_sigma_s**2
        self.floor2 = attitude_floor_rad**2
        self.last: tuple[int, np.ndarray, np.ndarray] | None = None
        self.intervals = 0
        self.x = np.zeros(self.n)  # (S params, mount, bias knots): the current estimate
        self.estimate: GyroScaleEstimate | None = None

    def _knot(self, t_ns: float) -> tuple[int, float]:
        tm = t_ns - self.t_start
        j = min(max(int(tm // self.knot_ns), 0), (self.n - 9) // 3 - 2)
        return j, (tm - j * self.knot_ns) / self.knot_ns

    def _bias_at(self, t_ns: float) -> np.ndarray:
        j, u = self._knot(t_ns)
        return (1.0 - u) * self.x[9 + 3 * j:12 + 3 * j] + u * self.x[12 + 3 * j:15 + 3 * j]

    def add_frame(self, t_ns: int, ecef_R_cam: np.ndarray, cov_cam_rad2: np.ndarray) -> float:
        """A solved frame; pairs it with the previous one. Returns the interval's length (s), 0 if not used.

        The interval is linearised at the current estimate (bias and S): a consumer gyro's
        turn-on bias (0.5 deg/s) alone turns a 150 s gap by 75 deg, far outside a linear model.
        """
        last, self.last = self.last, (int(t_ns), np.asarray(ecef_R_cam), np.asarray(cov_cam_rad2))
        if last is None or not (0 < (t_ns - last[0]) / NS_PER_S <= MAX_INTERVAL_S):
            return 0.0
        t0, C0, cov0 = last
        t1, C1, cov1 = self.last
        dt_s = (t1 - t0) / NS_PER_S
        # the inertial rotation of the camera: ECEF attitudes with the Earth's turn between them put back
        dC = C0.T @ so3_exp(earth.EARTH_RATE_ECEF_RAD_S * dt_s) @ C1
        j, u = self._knot(0.5 * (t0 + t1))
        S0, b0 = sym_from_params(self.x[:6]), self._bias_at(0.5 * (t0 + t1))
        dR_plate = self.R_bc0 @ dC @ self.R_bc0.T
        # short intervals: the plates' mean rate as the regressor (noise-free); over a long gap (a
        # turn) the rotation dwarfs the gyro noise and the gyro's own rates are used
        reg = so3_log(dR_plate) / dt_s if dt_s <= 3.0 else None
        dR, sum_P, sum_PO = integrate_interval(self.t, self.w, t0, t1, b0, S0, reg)
        r = so3_log(dR.T @ dR_plate)
        if not np.all(np.isfinite(r)) or np.linalg.norm(r) > 0.2:  # a false match, or the gyro far off: skip
            return 0.0
        cols = np.r_[0:9, 9 + 3 * j:15 + 3 * j]
        A = np.zeros((3, 15))
        A[:, 0:6] = -dR.T @ sum_PO
        A[:, 6:9] = self.R_bc0 @ (np.eye(3) - dC.T)
        Ab = -dR.T @ sum_P
        A[:, 9:12], A[:, 12:15] = (1.0 - u) * Ab, u * Ab
        # r is linear about the estimate x0 except for the mount term, which enters in full
        x0 = self.x[cols].copy()
        x0[6:9] = 0.0
        w0 = self.w[min(int(np.searchsorted(self.t, t0)), len(self.t) - 1)]
        w1 = self.w[min(int(np.searchsorted(self.t, t1)), len(self.t) - 1)]
        cov = self.R_bc0 @ (dC.T @ cov0 @ dC + cov1) @ self.R_bc0.T
        cov += np.eye(3) * (self.arw2 * dt_s + 2.0 * self.floor2 + self.ts2 * (w0 @ w0 + w1 @ w1))
        W = np.linalg.inv(cov)
        self.N[np.ix_(cols, cols)] += A.T @ W @ A
        self.rhs[cols] += A.T @ W @ (r + A @ x0)
        self.intervals += 1
        return dt_s

    def solve(self) -> GyroScaleEstimate:
        # the bias knots make N banded but for the 9 constants; dense is fast at these sizes (2 h: 375)
        L, lower = cho_factor(self.N, lower=True)
        x = self.x = cho_solve((L, lower), self.rhs)
        # var of the first 9: the squared columns of L^-1 (N^-1 = L^-T L^-1)
        cols = solve_triangular(L, np.eye(self.n)[:, :9], lower=True)
        var = np.sum(cols**2, axis=0)
        self.estimate = GyroScaleEstimate(sym_from_params(x[:6]), np.sqrt(var[:6]), x[6:9].copy(), self.intervals,
                                          cols[:, :6].T @ cols[:, :6])
        return self.estimate

    def centre_prior(self, params: np.ndarray, cov: np.ndarray) -> None:
        """Start from a calibration carried from an earlier flight: the prior of S's 6 parameters centred on
        ``params`` with covariance ``cov`` instead of zero +- the datasheet (before any frame)."""
        if self.intervals:
            raise RuntimeError("centre_prior: call it before the first frame")
        W = np.linalg.inv(np.asarray(cov, dtype=np.float64))
        self.N[:6, :6] = 0.5 * (W + W.T)
        self.rhs[:6] = self.N[:6, :6] @ np.asarray(params, dtype=np.float64)
        self.x[:6] = params
