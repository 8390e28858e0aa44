"""Estimate vs GNSS truth: explicit time association, horizontal/vertical error, consistency.

Pure math on ``GnssStream``s (no I/O): the CLI and benchmarks read the logs
and format the result. Association is explicit: an estimate is compared with
the truth interpolated to its time, and only when a truth sample lies within
``max_diff_s`` of it (unmatched estimates are counted, not silently dropped).
Zenith fixes are astronomical and GNSS is geodetic; they differ by the
deflection of the vertical, which this comparison leaves in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from starfusion.earth import north_east_error_m
from starfusion.errors import InputError
from starfusion.timeutil import NS_PER_S


@dataclass(frozen=True)
class ErrorStats:
    rms_m: float
    median_m: float
    p95_m: float
    max_m: float

    @classmethod
    def of(cls, err_m: np.ndarray) -> "ErrorStats":
        e = np.abs(np.asarray(err_m, dtype=np.float64))
        e = e[np.isfinite(e)]
        if len(e) == 0:
            return cls(*(float("nan"),) * 4)
        return cls(float(np.sqrt(np.mean(e**2))), float(np.median(e)), float(np.percentile(e, 95)), float(e.max()))


@dataclass(frozen=True)
class Evaluation:
    """Errors of matched estimates; ``north_m``/``east_m``/``up_m`` per matched estimate.

    nees: horizontal normalised estimation error squared (2 DOF, ideal mean 2),
    NaN where the estimate has no usable covariance.
    """

    t_ns: np.ndarray
    north_m: np.ndarray
    east_m: np.ndarray
    up_m: np.ndarray
    nees: np.ndarray
    unmatched: int
    horizontal: ErrorStats
    vertical: ErrorStats

    @property
    def matched(self) -> int:
        return int(len(self.t_ns))

    @property
    def mean_nees(self) -> float:
        v = self.nees[np.isfinite(self.nees)]
        return float(np.mean(v)) if len(v) else float("nan")

    def to_dict(self) -> dict:
        def stats(s: ErrorStats) -> dict:
            return {k: (None if not np.isfinite(v) else v) for k, v in vars(s).items()}

        return {
            "matched": self.matched,
            "unmatched": self.unmatched,
            "horizontal_m": stats(self.horizontal),
            "vertical_m": stats(self.vertical),
            "mean_horizontal_nees": None if not np.isfinite(self.mean_nees) else self.mean_nees,
        }


def _unwrap_deg(lon_deg: np.ndarray) -> np.ndarray:
    return np.degrees(np.unwrap(np.radians(lon_deg)))


def evaluate_track(estimate, truth, *, max_diff_s: float = 0.2) -> Evaluation:
    """Compare an estimate stream with a truth stream (both ``GnssStream``)."""
    if not (np.isfinite(max_diff_s) and max_diff_s > 0):
        raise InputError(f"max_diff_s={max_diff_s}: pass a positive number of seconds")
    if len(truth) < 2:
        raise InputError(f"the truth has {len(truth)} GNSS samples: pass a log with /gps/fix at a steady rate")
    t_true = truth.t_ns.astype(np.float64)
    t_est = estimate.t_ns.astype(np.float64)
    idx = np.clip(np.searchsorted(t_true, t_est), 1, len(t_true) - 1)
    nearest = np.minimum(np.abs(t_true[idx] - t_est), np.abs(t_true[idx - 1] - t_est))
    inside = (t_est >= t_true[0]) & (t_est <= t_true[-1]) & (nearest <= max_diff_s * NS_PER_S)
    lat_t = np.interp(t_est, t_true, truth.latitude_deg)
    lon_t = np.interp(t_est, t_true, _unwrap_deg(truth.longitude_deg))
    alt_t = np.interp(t_est, t_true, truth.altitude_m)
    lat, lon, alt = estimate.latitude_deg, estimate.longitude_deg, estimate.altitude_m
    north, east = north_east_error_m(lat_t, lon_t, lat, lon)
    up = alt - alt_t
    # NavSatFix covariance is East-North-Up
    c = estimate.covariance_m2
    cov_ne = np.stack((np.stack((c[:, 1, 1], c[:, 1, 0]), -1), np.stack((c[:, 0, 1], c[:, 0, 0]), -1)), -2)
    e = np.stack((north, east), -1)
    nees = np.full(len(e), np.nan)
    good = np.all(np.isfinite(cov_ne), axis=(1, 2)) & (np.linalg.det(cov_ne) > 0)
    if good.any():
        nees[good] = np.einsum("ni,ni->n", e[good], np.linalg.solve(cov_ne[good], e[good][..., None])[..., 0])
    m = inside
    return Evaluation(
        t_ns=estimate.t_ns[m], north_m=north[m], east_m=east[m], up_m=up[m], nees=nees[m],
        unmatched=int(np.count_nonzero(~m)), horizontal=ErrorStats.of(np.hypot(north[m], east[m])),
        vertical=ErrorStats.of(up[m]),
    )


def plot_evaluation(ev: Evaluation, estimate, truth, out_dir, label: str) -> list:
    """Error-versus-time and track plots as PNG files in ``out_dir``; returns their paths."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = truth.t_ns[0]
    paths = []
    fig, ax = plt.subplots(figsize=(9, 4))
    ts = (ev.t_ns - t0) / NS_PER_S
    ax.plot(ts, np.hypot(ev.north_m, ev.east_m), ".", ms=3, label="horizontal")
    ax.plot(ts, ev.north_m, lw=0.6, label="north")
    ax.plot(ts, ev.east_m, lw=0.6, label="east")
    ax.set_xlabel("time since start of truth (s)")
    ax.set_ylabel("error (m)")
    ax.set_title(f"{label}: horizontal RMS {ev.horizontal.rms_m:.1f} m, 95th {ev.horizontal.p95_m:.1f} m")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    paths.append(_save(fig, out / f"{label}_error.png"))
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(truth.longitude_deg, truth.latitude_deg, "k-", lw=1, label="GNSS truth")
    ax.plot(estimate.longitude_deg, estimate.latitude_deg, ".", ms=3, label=label)
    ax.set_xlabel("longitude (deg)")
    ax.set_ylabel("latitude (deg)")
    ax.set_aspect(1.0 / max(np.cos(np.radians(np.mean(truth.latitude_deg))), 1e-3))
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    paths.append(_save(fig, out / f"{label}_track.png"))
    return paths


def _save(fig, path):
    """The figure as a PNG at ``path``, renamed into place when written (``starfusion.outputs``)."""
    import matplotlib.pyplot as plt

    from starfusion.outputs import DurableOutput

    output = DurableOutput(path, option="--plot-dir")
    try:
        fig.savefig(output.partial, dpi=110, format="png")
    finally:
        plt.close(fig)
    return output.commit()
