"""``summarize(log)``: a human-readable account of a FlightLog (no I/O, no CLI)."""

from __future__ import annotations

import numpy as np

from starfusion.flightlog.checks import BARO_MIN_PLAUSIBLE_PA
from starfusion.flightlog import rosbag2_dir
from starfusion.flightlog.rosbag2_dir import Rosbag2Metadata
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
    lines += _topic_table(log)
    lines.append(
        f"  streams: imu {len(log.imu)}, frames {log.n_frames}, gnss {len(log.gnss)}, baro {len(log.baro)}, truth {len(log.truth)}, "
        f"zenith fixes {len(log.zenith_fixes)}"
        + "".join(f", trajectory[{k}] {len(v)}" for k, v in log.trajectories.items())
    )
    lines += _sources(log)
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
    lines += _metadata_lines(log)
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
    return "\n".join(_fit(lines))


def _fit(lines: list[str]) -> list[str]:
    """Lines longer than the screen wrapped under their own indent (table rows are sized to fit already)."""
    import textwrap

    out = []
    for line in lines:
        if len(line) <= WIDTH:
            out.append(line)
            continue
        indent = " " * (len(line) - len(line.lstrip()))
        out += textwrap.wrap(line.strip(), WIDTH, initial_indent=indent, subsequent_indent=indent + "  ",
                             break_on_hyphens=False, break_long_words=False)
    return out


def _sources(log: FlightLog) -> list[str]:
    """Which topic serves each stream and why, and the sensors' mounting through the tf tree."""
    import textwrap

    out = []
    defaults = [f"{role}={c.topic}" for role, c in log.topic_choices.items() if c.reason == "the default name"]
    if defaults:
        out += textwrap.wrap("streams read from (default names): " + ", ".join(defaults), 100,
                             initial_indent="  ", subsequent_indent="    ")
    for role, c in log.topic_choices.items():
        if c.reason not in ("absent", "the default name"):
            out.append(f"  stream {role} <- {c.topic or '(none)'}: {c.reason}")
    if log.recorder_latency_ms:
        out += textwrap.wrap("recorder latency (log time - header stamp; the stamps are used): " + ", ".join(
            f"{t} median {med:.1f} ms, max {mx:.1f} ms" for t, (med, mx) in log.recorder_latency_ms.items()), 100,
            initial_indent="  ", subsequent_indent="    ")
    m = log.mounting
    if m is not None:
        out.append(f"  body frame {m.body_frame} ({m.body_axes.upper()}): IMU via {' -> '.join(m.imu_chain)}")
        out.append(f"    camera via {' -> '.join(m.camera_chain)}")
    return out


# -- the topic table, the bag and the metadata records: sized to fit a terminal ------------------------------

WIDTH = 100  # log-info's lines stay within this many columns (a long type name may push one past it)
_MIN_TOPIC_COLUMN = 28
_MAX_VALUE_CHARS = 80  # longer metadata values are cut, with their length


def _topic_table(log: FlightLog) -> list[str]:
    """One row per topic; the topic column fits the longest name, or, where that does not fit in WIDTH,
    a longer name gets a line of its own and its row follows, aligned."""
    rows = []
    for ti in log.topics.values():
        span = "-" if ti.first_t_ns is None else f"{(ti.last_t_ns - ti.first_t_ns) / NS_PER_S:.2f}"
        rows.append((ti.topic, ", ".join(ti.schema_names), f"{ti.message_count:>9} "
                     f"{_rate(ti.message_count, ti.first_t_ns, ti.last_t_ns):>8} {span:>9}"))
    type_w = max([len("type")] + [len(r[1]) for r in rows])
    fixed = 2 + 1 + type_w + 1 + 9 + 1 + 8 + 1 + 9
    longest = max([len("topic")] + [len(r[0]) for r in rows])
    topic_w = min(longest, max(_MIN_TOPIC_COLUMN, WIDTH - fixed))
    out = [f"  {'topic':<{topic_w}} {'type':<{type_w}} {'messages':>9} {'rate Hz':>8} {'span s':>9}"]
    for topic, types, numbers in rows:
        if len(topic) > topic_w:
            out.append(f"  {topic}")
            topic = ""
        out.append(f"  {topic:<{topic_w}} {types:<{type_w}} {numbers}")
    return out


def _bag(log: FlightLog) -> tuple[Rosbag2Metadata | None, str]:
    """The rosbag2 metadata: a directory's metadata.yaml, else a file's ``rosbag2`` record -> (metadata, where from)."""
    if log.bag is not None:
        return log.bag, "metadata.yaml"
    text = log.metadata.get(rosbag2_dir.MCAP_RECORD, {}).get(rosbag2_dir.MCAP_RECORD_KEY)
    if text is None:
        return None, ""
    try:
        return rosbag2_dir.parse_metadata(text), "the file's rosbag2 record"
    except rosbag2_dir.BagMetadataError:
        return None, ""


def _short(value: str) -> str:
    value = value.replace("\n", "\\n")
    if len(value) <= _MAX_VALUE_CHARS:
        return value
    tail = f"... ({len(value)} chars)"
    return value[: _MAX_VALUE_CHARS - len(tail)] + tail


def _metadata_lines(log: FlightLog) -> list[str]:
    """The bag in one line (never rosbag2's serialized_metadata itself), then each metadata record, values cut short."""
    import textwrap

    out = []
    bag, where = _bag(log)
    if bag is not None:
        out += textwrap.wrap(f"bag ({where}): {bag.describe()}", WIDTH, initial_indent="  ", subsequent_indent="    ")
        if len(bag.files) > 1:
            counts = {f.path: f.message_count for f in bag.file_info}
            names = [f + (f" ({counts[f]} messages)" if counts.get(f) is not None else "") for f in bag.files]
            out += textwrap.wrap("bag files: " + ", ".join(names), WIDTH, initial_indent="  ", subsequent_indent="    ")
    if log.truth.metadata:
        out += textwrap.wrap("truth metadata: " + ", ".join(sorted(log.truth.metadata)), WIDTH,
                             initial_indent="  ", subsequent_indent="    ")
    for name, values in log.metadata.items():
        if name == "starfusion.truth":
            continue
        items = dict(values)
        if name == rosbag2_dir.MCAP_RECORD and rosbag2_dir.MCAP_RECORD_KEY in items:
            text = items.pop(rosbag2_dir.MCAP_RECORD_KEY)
            if bag is None:  # not summarised above: say what it is
                out.append(f"  metadata {name}: {rosbag2_dir.MCAP_RECORD_KEY} ({len(text)} chars, not readable as bag metadata)")
            if not items:
                continue
        pairs = [f"{k}={_short(str(v))}" for k, v in sorted(items.items())]
        line = f"  metadata {name}: " + ", ".join(pairs)
        if len(line) <= WIDTH:
            out.append(line)
        else:
            out.append(f"  metadata {name}:")
            out += [f"    {p}" for p in pairs]
    return out


def data_loss_verdict(log: FlightLog) -> str:
    """One line: whether data in the file did not reach the streams, and what else was damaged."""
    lost = sorted({str(i.kind) for i in log.issues if i.kind in LOSS_KINDS})
    damaged = [i for i in log.issues if i.kind == IssueKind.DAMAGED]
    if lost:
        return f"data lost: yes ({', '.join(lost)})"
    if damaged:
        return f"data lost: none; {len(damaged)} damaged part(s) that hold no data (see the issues)"
    return "data lost: none"
