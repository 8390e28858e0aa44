"""Frames plate-solved in a worker process, so the live session's other threads keep the interpreter.

A solve is mostly Python (detection, matching, refits): in a thread it would
hold the GIL for half a second and stall the IMU's ingest and the outputs.
One worker process keeps one solver (its star database loaded once); the
estimator thread waits on the result, which frees the interpreter meanwhile.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing

import numpy as np

_worker = None  # the worker process's FrameSolver


def _init(camera, body_R_cam) -> None:
    global _worker
    from starfusion.fusion.flightlog_fusion import FrameSolver

    _worker = FrameSolver(camera, body_R_cam, None)


def _ready(t_utc_ns: int) -> bool:
    """Load what a first solve would: the pattern database and the catalogue at the epoch (~10 s)."""
    from starfusion.solvers.epoch import jyear_from_utc_ns

    epoch = jyear_from_utc_ns(int(t_utc_ns))
    for name in ("database", "catalog_at"):
        if hasattr(_worker.solver, name):
            getattr(_worker.solver, name)(epoch)
    return True


def _solve(frame, up_cam, near):
    _worker.sensors = near
    _worker.observe(0, frame, up_cam)
    return _worker.fixes[0]


class SolverProcess:
    """``solve(frame, up_cam, near) -> ZenithFix`` in one worker process (``near``: the samples around it)."""

    def __init__(self, camera, body_R_cam: np.ndarray):
        # spawn: a fork of a process with GTSAM and threads running is not safe
        self._pool = cf.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_init,
                                            initargs=(camera, np.asarray(body_R_cam)))

    def warm_up(self, t_utc_ns: int) -> None:
        """Start the worker and load its star database and catalogue for ``t_utc_ns`` now, not at the first frame."""
        self._pool.submit(_ready, int(t_utc_ns)).result()

    def solve(self, frame, up_cam, near):
        return self._pool.submit(_solve, frame, up_cam, near).result()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
