"""A sink's writer thread: ``offer(state)`` never blocks; the newest state is written at most ``rate_hz``.

Outputs over serial ports and TCP can block (a full buffer, a slow client);
the session's thread must not. The worker keeps only the newest state it has
not written yet (an older one is dropped: a position is worth its age), and
writes at most ``rate_hz`` times a second; it never repeats a state.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

from starfusion.errors import InputError
from starfusion.live.events import LiveState

log = logging.getLogger(__name__)


class LatestStateWorker:
    def __init__(self, write: Callable[[LiveState], None], rate_hz: float | None, name: str):
        if rate_hz is not None and not rate_hz > 0:
            raise InputError(f"{name}: rate_hz {rate_hz}: pass a positive rate (Hz) or None for every state")
        self._write, self.name = write, name
        self.period_s = 0.0 if rate_hz is None else 1.0 / float(rate_hz)
        self._cond = threading.Condition()
        self._pending: LiveState | None = None
        self._closing = False
        self.written = 0
        self.dropped = 0
        self.errors = 0
        self.last_error: str = ""
        self._thread = threading.Thread(target=self._run, name=f"{name}-writer", daemon=True)
        self._thread.start()

    def offer(self, state: LiveState) -> None:
        with self._cond:
            if self._closing:
                return
            if self._pending is not None:
                self.dropped += 1
            self._pending = state
            self._cond.notify()

    def close(self, timeout_s: float = 2.0) -> None:
        """Write what is pending (rate limit waived), then stop the thread."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout=timeout_s)

    def _run(self) -> None:
        last = -float("inf")
        while True:
            with self._cond:
                while self._pending is None and not self._closing:
                    self._cond.wait()
                if self._pending is None:
                    return
                wait = last + self.period_s - time.monotonic()
                if wait > 0 and not self._closing:
                    self._cond.wait(timeout=wait)  # a newer state may replace this one meanwhile
                    if time.monotonic() < last + self.period_s and not self._closing:
                        continue
                state, self._pending = self._pending, None
            last = time.monotonic()
            try:
                self._write(state)
                self.written += 1
            except Exception as exc:  # a closed socket, an unplugged port: keep going, say it once per kind
                self.errors += 1
                text = f"{type(exc).__name__}: {exc}"
                if text != self.last_error:
                    log.warning("%s: write failed: %s", self.name, text)
                self.last_error = text


__all__ = ["LatestStateWorker"]
