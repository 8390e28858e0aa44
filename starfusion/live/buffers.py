"""Growing sample buffers for a live session (pure: numpy only).

Samples arrive in batches; the estimator walks the whole stream as arrays
(``ImuModel.extend``), so the buffers keep one contiguous array each and
grow by doubling (appending a second of 100 Hz samples stays O(batch)).
Samples whose stamp is not after the last one are dropped and counted.
"""

from __future__ import annotations

import threading

import numpy as np

from starfusion.flightlog.types import BaroStream, GnssStream, ImuStream


class _Series:
    def __init__(self, width: int, capacity: int = 4096):
        self.t = np.zeros(capacity, np.int64)
        self.v = np.zeros((capacity, width))
        self.n = 0
        self.dropped = 0
        # the ingest thread appends while the estimator and output threads read: short critical sections
        self.lock = threading.Lock()

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, values) of the samples so far: views that later appends do not change."""
        with self.lock:
            return self.t[:self.n], self.v[:self.n]

    def append(self, t_ns: np.ndarray, values: np.ndarray) -> None:
        with self.lock:
            self._append(t_ns, values)

    def _append(self, t_ns: np.ndarray, values: np.ndarray) -> None:
        t_ns = np.asarray(t_ns, dtype=np.int64)
        values = np.asarray(values, dtype=np.float64).reshape(len(t_ns), -1)
        last = self.t[self.n - 1] if self.n else np.iinfo(np.int64).min
        keep = np.ones(len(t_ns), bool)
        for k, t in enumerate(t_ns):  # strictly increasing, also within the batch
            if t <= last or not np.all(np.isfinite(values[k])):
                keep[k] = False
            else:
                last = t
        self.dropped += int(np.count_nonzero(~keep))
        t_ns, values = t_ns[keep], values[keep]
        need = self.n + len(t_ns)
        if need > len(self.t):
            cap = max(need, 2 * len(self.t))
            self.t = np.concatenate([self.t[:self.n], np.zeros(cap - self.n, np.int64)])
            self.v = np.concatenate([self.v[:self.n], np.zeros((cap - self.n, self.v.shape[1]))])
        self.t[self.n:need] = t_ns
        self.v[self.n:need] = values
        self.n = need

    @property
    def last_t_ns(self) -> int | None:
        with self.lock:
            return int(self.t[self.n - 1]) if self.n else None

    def window(self, t_lo_ns: int, t_hi_ns: int, pad: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the samples in [t_lo, t_hi], with ``pad`` more either side where there are some."""
        t, v = self.arrays()
        lo = max(int(np.searchsorted(t, t_lo_ns)) - pad, 0)
        hi = min(int(np.searchsorted(t, t_hi_ns, side="right")) + pad, len(t))
        return t[lo:hi].copy(), v[lo:hi].copy()


class LiveSensors:
    """The IMU and barometer samples received so far, shaped as a flight log's streams.

    ``imu_body`` is the whole stream (views into the buffer: valid until the
    next append); ``around(t_ns, half_s)`` a log-like object with the samples
    near one frame, for solving it (``FrameSolver``).
    """

    def __init__(self):
        self._imu = _Series(6)
        self._baro = _Series(2, 1024)

    def add_imu(self, t_ns, accel_body_m_s2, gyro_body_rad_s) -> None:
        self._imu.append(t_ns, np.hstack([np.reshape(accel_body_m_s2, (-1, 3)), np.reshape(gyro_body_rad_s, (-1, 3))]))

    def add_baro(self, t_ns, pressure_pa, variance_pa2) -> None:
        self._baro.append(t_ns, np.column_stack([np.ravel(pressure_pa), np.ravel(variance_pa2)]))

    @property
    def imu_last_t_ns(self) -> int | None:
        return self._imu.last_t_ns

    @property
    def dropped(self) -> dict[str, int]:
        return {"imu": self._imu.dropped, "baro": self._baro.dropped}

    @property
    def n_imu(self) -> int:
        return self._imu.n

    @property
    def imu_body(self) -> ImuStream:
        return _imu_view(*self._imu.arrays())

    @property
    def baro(self) -> BaroStream:
        t, v = self._baro.arrays()
        return BaroStream(t.copy(), v[:, 0].copy(), v[:, 1].copy()) if len(t) else BaroStream.empty()

    def baro_heights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(t_ns, standard-atmosphere height m, sigma m), as ``flightlog_fusion.baro_heights`` gives for a log."""
        from starfusion.fusion.flightlog_fusion import baro_heights

        return baro_heights(self) if self._baro.n else None

    def window(self, t_from_ns: int, t_to_ns: int) -> "_ImuView":
        """A copy of the IMU samples spanning [t_from, t_to], with one sample either side when there is one."""
        return _imu_view(*self._imu.window(t_from_ns, t_to_ns, pad=1))

    def around(self, t_ns: int, half_s: float) -> "_Near":
        imu = _imu_view(*self._imu.window(int(t_ns - half_s * 1e9), int(t_ns + half_s * 1e9)))
        tb, vb = self._baro.window(int(t_ns - 5e9), int(t_ns + 5e9))
        return _Near(imu, BaroStream(tb, vb[:, 0], vb[:, 1]) if len(tb) else BaroStream.empty())


class _Near:
    """The samples around one frame, shaped as a FlightLog's (``imu_body``, ``baro``, ``gnss``)."""

    def __init__(self, imu: ImuStream, baro: BaroStream):
        self.imu_body, self.baro, self.gnss = imu, baro, GnssStream.empty("gps", "geodetic")


class _ImuView:
    """An ImuStream's fields over buffer views, without ImuStream's copy and checks (the buffer checked them)."""

    __slots__ = ("t_ns", "accel_body_m_s2", "gyro_body_rad_s", "frame_id")

    def __init__(self, t: np.ndarray, v: np.ndarray):
        self.t_ns, self.accel_body_m_s2, self.gyro_body_rad_s, self.frame_id = t, v[:, :3], v[:, 3:], "body"

    def __len__(self) -> int:
        return len(self.t_ns)


def _imu_view(t: np.ndarray, v: np.ndarray):
    return _ImuView(t, v)
