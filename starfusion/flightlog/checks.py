"""Checks on raw per-topic samples, in file order (pure numpy, no I/O).

The reader gathers each topic's samples as they appear in the file, then
``clean`` decides what to keep and reports every decision as a ``LogIssue``
(policy in docs/flight_log.md, "Issues"):

- header stamp 0: the MCAP log_time is used instead (``stamp_missing``);
- log_time != header stamp: reported once per topic, the header stamp is
  used (``stamp_mismatch``);
- NaN/inf in a required value: the sample is dropped (``nonfinite``);
- caller-specific rejections (out-of-range latitude, non-unit quaternion);
- a stamp equal to an earlier kept sample's: the later sample is dropped
  (``duplicate_stamp``; the first one in file order is kept);
- stamps that go backwards: the samples are sorted by stamp, stable
  (``non_monotonic``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from starfusion.earth import STANDARD_GRAVITY_M_S2
from starfusion.flightlog.types import LOSS_KINDS, IssueKind, LogIssue

from starfusion.timeutil import NS_PER_S
# 2000-01-01T00:00:00Z: no star-camera flight log predates it; smaller stamps
# are a clock counting from boot, not POSIX UTC.
POSIX_2000_NS = 946_684_800 * NS_PER_S
# 2000 deg/s, the largest full-scale range of common MEMS gyros.
GYRO_MAX_PLAUSIBLE_RAD_S = 35.0
MAX_INFO_INDICES = 1000


def describe_indices(idx, limit: int = 6) -> str:
    idx = [int(i) for i in idx]
    shown = ", ".join(f"#{i}" for i in idx[:limit])
    return shown + (f" and {len(idx) - limit} more" if len(idx) > limit else "")


@dataclass
class Rejection:
    """Samples a caller wants dropped, with why (``mask`` True = drop)."""

    mask: np.ndarray
    kind: IssueKind
    reason: str


# rosbag2 logs the time a message was received: a frame arrives after its exposure and readout.
RECORDER_LATENCY_MAX_NS = 2_000_000_000


def is_recorder_latency(log_minus_stamp_ns: np.ndarray) -> bool:
    """log_time - stamp all within [0, 2 s]: a recorder's receive delay, not a clock problem (no issue)."""
    d = np.asarray(log_minus_stamp_ns)
    return bool(d.size) and int(d.min()) >= 0 and int(d.max()) <= RECORDER_LATENCY_MAX_NS


def clean(
    topic: str,
    stamp_ns: np.ndarray,
    log_time_ns: np.ndarray,
    finite_values: list[np.ndarray],
    rejections: list[Rejection] | None = None,
    message_index: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, list[LogIssue]]:
    """-> (kept sample positions in the inputs, sorted by stamp; their stamps; issues).

    finite_values: arrays (N, ...) whose every entry must be finite for a
    sample to be kept. message_index: each sample's message index on the
    topic in file order (default 0..N-1), used in the issues.
    """
    issues: list[LogIssue] = []
    t = np.asarray(stamp_ns, dtype=np.int64).copy()
    log_t = np.asarray(log_time_ns, dtype=np.int64)
    n = len(t)
    if n == 0:
        return np.zeros(0, np.int64), t, issues
    mi = np.arange(n) if message_index is None else np.asarray(message_index, dtype=np.int64)

    def issue(kind: IssueKind, positions: np.ndarray, text: str) -> None:
        idx = mi[positions]
        # every dropped sample is listed; informational kinds keep the first MAX_INFO_INDICES
        listed = idx if kind in LOSS_KINDS else idx[:MAX_INFO_INDICES]
        issues.append(LogIssue(topic, int(idx[0]), kind, text.format(idx=describe_indices(idx)), tuple(int(i) for i in listed)))

    zero = t == 0
    if zero.any():
        idx = np.flatnonzero(zero)
        t[zero] = log_t[zero]
        issue(IssueKind.STAMP_MISSING, idx, f"{len(idx)} of {n} messages have a zero header stamp ({{idx}}); their MCAP log_time is used")
    mism = (~zero) & (t != log_t)
    if mism.any() and not is_recorder_latency(log_t[mism] - t[mism]):
        idx = np.flatnonzero(mism)
        off_ms = (log_t[idx] - t[idx]) / 1e6
        issue(IssueKind.STAMP_MISMATCH, idx,
              f"MCAP log_time differs from the header stamp on {len(idx)} of {n} messages ({{idx}}; "
              f"log_time - stamp: median {np.median(off_ms):.3f} ms, range {off_ms.min():.3f}..{off_ms.max():.3f} ms); "
              "the header stamp (sensor time) is used")

    keep = np.ones(n, bool)
    bad = np.zeros(n, bool)
    for v in finite_values:
        v = np.asarray(v, dtype=np.float64).reshape(n, -1)
        bad |= ~np.isfinite(v).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        issue(IssueKind.NONFINITE, idx, f"{len(idx)} samples contain NaN or inf ({{idx}}); dropped")
        keep &= ~bad
    for rej in rejections or []:
        m = np.asarray(rej.mask, bool) & keep
        if m.any():
            idx = np.flatnonzero(m)
            issue(rej.kind, idx, f"{len(idx)} samples {rej.reason} ({{idx}}); dropped")
            keep &= ~m

    kept = np.flatnonzero(keep)
    tk = t[kept]
    # first occurrence of each stamp in file order wins
    _, first = np.unique(tk, return_index=True)
    dup_mask = np.ones(len(kept), bool)
    dup_mask[first] = False
    if dup_mask.any():
        idx = kept[dup_mask]
        issue(IssueKind.DUPLICATE_STAMP, idx,
              f"{len(idx)} samples repeat the stamp of an earlier sample ({{idx}}); the first in file order is kept, the repeats dropped")
        kept = kept[~dup_mask]
        tk = tk[~dup_mask]
    back = np.zeros(len(tk), bool)
    if len(tk) > 1:
        back[1:] = tk[1:] < np.maximum.accumulate(tk)[:-1]
    if back.any():
        idx = kept[back]
        issue(IssueKind.NON_MONOTONIC, idx,
              f"{len(idx)} samples have stamps earlier than a sample before them in the file ({{idx}}); "
              "all samples are sorted by stamp (none dropped)")
        order = np.argsort(tk, kind="stable")
        kept, tk = kept[order], tk[order]

    if len(tk) and np.median(tk) < POSIX_2000_NS:
        issues.append(
            LogIssue(topic, None, IssueKind.TIME_BASE,
                     f"stamps are around {np.median(tk) / NS_PER_S:.1f} s since 1970, before 2000: the clock looks like time since boot, "
                     "not POSIX UTC; star fixes need UTC (docs/conventions.md, Time)")
        )
    return kept, tk, issues


def imu_unit_checks(topic: str, index: np.ndarray, accel_m_s2: np.ndarray, gyro_rad_s: np.ndarray) -> list[LogIssue]:
    """Magnitude heuristics for deg/s gyros and g-unit accelerometers (flagged, never rescaled).

    index: file-order message index of each sample.
    """
    issues: list[LogIssue] = []
    if len(accel_m_s2) == 0:
        return issues
    rate = np.linalg.norm(gyro_rad_s, axis=1)
    over = rate > GYRO_MAX_PLAUSIBLE_RAD_S
    if over.any():
        idx = index[over]
        issues.append(
            LogIssue(topic, int(idx[0]), IssueKind.UNITS_SUSPECT,
                     f"gyro magnitude reaches {rate.max():.1f} rad/s on {len(idx)} samples ({describe_indices(idx)}), beyond "
                     f"{GYRO_MAX_PLAUSIBLE_RAD_S:.0f} rad/s (2000 deg/s, the largest MEMS range): the rates look like deg/s. "
                     "Values are kept as written (not rescaled); /imu must carry rad/s",
                     tuple(int(i) for i in idx))
        )
    g = float(np.median(np.linalg.norm(accel_m_s2, axis=1)))
    hint = None
    if 0.5 <= g < 2.0:
        hint = f"about 1, which suggests the accelerometer is in g (x {STANDARD_GRAVITY_M_S2} would give m/s^2)"
    elif 500.0 <= g < 2000.0:
        hint = "about 1000, which suggests milli-g"
    elif g < 0.5:
        hint = "about 0, which suggests gravity was removed (linear acceleration); /imu must carry specific force"
    if hint is not None:
        issues.append(
            LogIssue(topic, None, IssueKind.UNITS_SUSPECT,
                     f"median accelerometer magnitude is {g:.3f}, {hint}; a vehicle near rest measures about 9.8 m/s^2. "
                     "Values are kept as written (not rescaled)")
        )
    return issues


# Static pressure in Pa: ~101,000 at sea level, ~22,600 at 11 km, 2,000 at ~26 km;
# the same pressures in hPa are at most ~1,100.
BARO_MIN_PLAUSIBLE_PA = 2000.0


def baro_unit_checks(topic: str, pressure_pa: np.ndarray) -> list[LogIssue]:
    """A median pressure below 2000 Pa suggests hPa/mbar or kPa (flagged, never rescaled)."""
    if len(pressure_pa) == 0:
        return []
    p = float(np.median(pressure_pa))
    if p >= BARO_MIN_PLAUSIBLE_PA:
        return []
    unit = "hPa (mbar)" if p >= 100.0 else "kPa" if p >= 10.0 else "bar or another unit"
    return [
        LogIssue(topic, None, IssueKind.UNITS_SUSPECT,
                 f"median pressure is {p:.4g}, which suggests {unit}; air pressure below ~26 km is above "
                 f"{BARO_MIN_PLAUSIBLE_PA:.0f} Pa. Values are kept as written (not rescaled); /baro must carry Pa")
    ]


def gap_checks(topic: str, index: np.ndarray, t_ns: np.ndarray, factor: float = 5.0, min_gap_s: float = 0.1) -> list[LogIssue]:
    """Intervals longer than ``factor`` x the median interval (and ``min_gap_s``)."""
    if len(t_ns) < 3:
        return []
    dt = np.diff(t_ns)
    med = float(np.median(dt))
    limit = max(factor * med, min_gap_s * NS_PER_S)
    big = np.flatnonzero(dt > limit)
    if not big.size:
        return []
    idx = index[big + 1]
    worst = float(dt.max()) / NS_PER_S
    return [
        LogIssue(topic, int(idx[0]), IssueKind.GAP,
                 f"{len(big)} gaps longer than {limit / NS_PER_S:.3f} s (median interval {med / 1e6:.3f} ms; longest {worst:.3f} s) "
                 f"before samples {describe_indices(idx)}; nothing is interpolated",
                 tuple(int(i) for i in idx))
    ]


def quaternion_norm_rejection(q: np.ndarray, tol: float = 1e-6) -> Rejection:
    dev = np.abs(np.linalg.norm(np.asarray(q, dtype=np.float64).reshape(len(q), 4), axis=1) - 1.0)
    with np.errstate(invalid="ignore"):
        mask = dev > tol
    return Rejection(mask, IssueKind.BAD_QUATERNION, f"have a quaternion whose norm is not 1 (beyond {tol:g})")
