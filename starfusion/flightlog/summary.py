"""``summarize(log)``: a human-readable account of a FlightLog (no I/O, no CLI)."""

from __future__ import annotations

import numpy as np

from starfusion.flightlog.checks import BARO_MIN_PLAUSIBLE_PA
from starfusion.flightlog.types import LOSS_KINDS, FlightLog, IssueKind
from starfusion.timeutil import NS_PER_S, format_utc_ns



def _rate(n: int, first: int | None, last: int | None) -> str:
    if n < 2 or first is None or last is None or last <= first:
        return "-"
    return f"{(n - 1) / ((last - first) / NS_PER_S):.3g}"


def summarize(log: FlightLog, max_issues: int = 40) -> str:
    """Topics (type, count, rate, span), time span, calibration, transforms and issues."""
    lines = [f"flight log {log.source}"]
    firsts = [ti.first_t_ns for ti in log.topics.values() if ti.first_t_ns is not None]
    lasts = [ti.last_t_ns for ti in log.topics.values() if ti.last_t_ns is not None]
    if firsts:
        t0, t1 = min(firsts), max(lasts)
        lines.append(f"  time {format_utc_ns(t0)} .. {format_utc_ns(t1)} ({(t1 - t0) / NS_PER_S:.3f} s, MCAP log times)")
    lines.append(f"  {'topic':<28} {'type':<34} {'messages':>9} {'rate Hz':>8} {'span s':>9}")
    for ti in log.topics.values():
        span = "-" if ti.first_t_ns is None else f"{(ti.last_t_ns - ti.first_t_ns) / NS_PER_S:.2f}"
        lines.append(f"  {ti.topic:<28} {', '.join(ti.schema_names):<34} {ti.message_count:>9} "
                     f"{_rate(ti.message_count, ti.first_t_ns, ti.last_t_ns):>8} {span:>9}")
    lines.append(
        f"  streams: imu {len(log.imu)}, frames {log.n_frames}, gnss {len(log.gnss)}, baro {len(log.baro)}, truth {len(log.truth)}, "
        f"zenith fixes {len(log.zenith_fixes)}"
        + "".join(f", trajectory[{k}] {len(v)}" for k, v in log.trajectories.items())
    )
    if log.n_frames:
        encs = sorted(set(log.frame_encodings))
        exp = log.frame_exposures_s[np.isfinite(log.frame_exposures_s)]
        exp_text = f"exposure {np.median(exp):.3g} s (median)" if exp.size else "exposure unknown"
        lines.append(f"  frames: {', '.join(encs)}, {exp_text}")
    ci = log.camera_info
    if ci is not None:
        lines.append(
            f"  camera: {ci.width_px}x{ci.height_px} px, fx {ci.K[0, 0]:.2f} fy {ci.K[1, 1]:.2f} cx {ci.K[0, 2]:.2f} cy {ci.K[1, 2]:.2f} px, "
            f"{ci.distortion_model or 'no'} distortion {list(ci.D)}"
        )
    for tf in log.static_transforms:
        angle = np.degrees(2 * np.arccos(min(1.0, abs(float(tf.parent_quat_wxyz_child[0])))))
        lines.append(f"  transform {tf.parent}->{tf.child}: rotation {angle:.4f} deg, translation {np.round(tf.translation_m, 4).tolist()} m")
    if log.gnss.t_ns.size:
        bad = int(np.sum(log.gnss.status < 0))
        lines.append(f"  gnss: {len(log.gnss)} fixes" + (f", {bad} without a fix (status < 0)" if bad else ""))
    if len(log.baro):
        from starfusion.baro import height_m_from_pressure_pa

        p = log.baro.pressure_pa
        sigma = np.sqrt(np.median(log.baro.variance_pa2))
        text = f"  baro: {len(log.baro)} samples, {p.min():.1f} .. {p.max():.1f} Pa"
        if p.min() >= BARO_MIN_PLAUSIBLE_PA:  # below that the units are suspect (see the issues)
            h = height_m_from_pressure_pa(np.array([p.max(), p.min()]))
            text += f" (standard-atmosphere height {h[0]:.1f} .. {h[1]:.1f} m)"
        text += f", sigma {sigma:.3g} Pa (median)" if sigma > 0 else ", variance unknown"
        lines.append(text)
    if log.truth.metadata:
        lines.append(f"  truth metadata: {', '.join(sorted(log.truth.metadata))}")
    for name, values in log.metadata.items():
        if name != "starfusion.truth":
            lines.append(f"  metadata {name}: " + ", ".join(f"{k}={v}" for k, v in sorted(values.items())))
    if not log.issues:
        lines.append("  no issues")
    else:
        lines.append(f"  issues ({len(log.issues)}):")
        order = sorted(log.issues, key=lambda i: (i.kind not in LOSS_KINDS, i.topic))
        for issue in order[:max_issues]:
            lines.append(f"    {issue}")
        if len(order) > max_issues:
            lines.append(f"    ... and {len(order) - max_issues} more")
    lines.append(f"  {data_loss_verdict(log)}")
    return "\n".join(lines)


def data_loss_verdict(log: FlightLog) -> str:
    """One line: whether data in the file did not reach the streams, and what else was damaged."""
    lost = sorted({str(i.kind) for i in log.issues if i.kind in LOSS_KINDS})
    damaged = [i for i in log.issues if i.kind == IssueKind.DAMAGED]
    if lost:
        return f"data lost: yes ({', '.join(lost)})"
    if damaged:
        return f"data lost: none; {len(damaged)} damaged part(s) that hold no data (see the issues)"
    return "data lost: none"
