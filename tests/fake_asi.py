"""A fake ZWO ASI SDK library object, installed as ``zwoasi.zwolib`` in tests (no camera, no libASICamera2).

zwoasi calls ``zwolib.ASI...`` with plain ints and with ctypes objects it
reads back (``c_int``, ``c_long``, the ``_ASI_CAMERA_INFO`` and
``_ASI_CONTROL_CAPS`` structures, a ``c_char`` array over the image buffer);
with a real library ctypes passes those by reference. The fake fills them in
the same way and returns the SDK's error codes (0 = success). Every call is
recorded in ``calls`` as ``(name, args)`` with ctypes outputs shown as
``"out"`` and the image buffer as ``("buf", size)``.

Time is the fake's own: ``clock()`` (host UTC ns) and ``sleep(s)`` advance
it, so a capture loop given both runs instantly. ``script`` says what
happens to exposure number k (0-based): "fail" (ASI_EXP_FAILED, camera still
there), "timeout" (stays ASI_EXP_WORKING), "unplug" (the camera goes away:
calls return ASI_ERROR_CAMERA_REMOVED and the camera count is 0 for
``unplugged_polls`` counts, then it is back).
"""

from __future__ import annotations

import ctypes
import time

import numpy as np

# zwoasi control types
GAIN, EXPOSURE, OFFSET, BANDWIDTH, FLIP, TEMPERATURE, HIGH_SPEED, COOLER_POWER, TARGET_TEMP, COOLER_ON = (
    0, 1, 5, 6, 9, 8, 14, 15, 16, 17)
RAW8, RAW16 = 0, 2
EXP_IDLE, EXP_WORKING, EXP_SUCCESS, EXP_FAILED = 0, 1, 2, 3
ERR_INVALID_INDEX, ERR_INVALID_ID, ERR_CLOSED, ERR_REMOVED, ERR_TIMEOUT = 1, 2, 4, 5, 11
START_NS = 1_764_000_000 * 1_000_000_000


class FakeAsiSdk:
    def __init__(self, *, name: str = "ZWO ASI178MM", max_w: int = 3096, max_h: int = 2080, cooler: bool = False,
                 bins=(1, 2, 3, 4), script: dict | None = None, unplugged_polls: int = 2, start_call_ns: int = 200_000,
                 temperature_c: float = 21.5, start_ns: int = START_NS, real_time: bool = False, fail_opens: int = 0):
        self.name, self.max_w, self.max_h, self.cooler, self.bins = name, max_w, max_h, cooler, tuple(bins)
        self.script = dict(script or {})
        self.unplugged_polls = unplugged_polls
        self.start_call_ns = start_call_ns  # how long ASIStartExposure takes (host clock)
        self.temperature_c = temperature_c
        self.t_ns = start_ns
        self.real_time = real_time  # the host's clock instead of the fake's (a capture run through the CLI)
        self.fail_opens = fail_opens  # ASIOpenCamera fails this many times (another program has the camera)
        self.calls: list[tuple[str, tuple]] = []
        self.connected = True
        self._polls_left = 0
        self.open = False
        self.values = {GAIN: 200, EXPOSURE: 10000, OFFSET: 10, BANDWIDTH: 50, FLIP: 0, HIGH_SPEED: 0, TEMPERATURE: 0,
                       TARGET_TEMP: 0, COOLER_ON: 0, COOLER_POWER: 0}
        self.roi = [max_w, max_h, 1, RAW8]
        self.start_pos = [0, 0]
        self.exposures = 0  # started
        self._exp: dict | None = None
        self.frames_read = 0

    # -- fake time --------------------------------------------------------------------------

    def clock(self) -> int:
        return time.time_ns() if self.real_time else self.t_ns

    def sleep(self, seconds: float) -> None:
        if self.real_time:
            time.sleep(seconds)
        else:
            self.t_ns += max(int(seconds * 1e9), 1)

    # -- helpers ----------------------------------------------------------------------------

    def _rec(self, name: str, *args) -> None:
        out = []
        for a in args:
            if isinstance(a, (int, bool, float, bytes, str)):
                out.append(int(a) if isinstance(a, bool) else a)
            elif isinstance(a, ctypes.Array) and a._type_ is ctypes.c_char:
                out.append(("buf", len(a)))
            else:
                out.append("out")
        self.calls.append((name, tuple(out)))

    def names(self, *, squeeze: bool = True) -> list[str]:
        """Call names in order; ``squeeze`` folds runs of the same polling call into one."""
        out: list[str] = []
        for name, _ in self.calls:
            if squeeze and out and out[-1] == name and name in ("ASIGetExpStatus", "ASIGetControlCaps"):
                continue
            out.append(name)
        return out

    def _gone(self) -> bool:
        return not self.connected

    def _controls(self) -> list[tuple]:
        # name, description, max, min, default, auto, writable, type
        c = [("Gain", "Gain", 510, 0, 200, 1, 1, GAIN),
             ("Exposure", "Exposure Time(us)", 2_000_000_000, 32, 10000, 1, 1, EXPOSURE),
             ("Offset", "offset", 600, 0, 10, 0, 1, OFFSET),
             ("BandWidth", "The total data transfer rate percentage", 100, 40, 50, 1, 1, BANDWIDTH),
             ("Flip", "Flip: 0->None 1->Horiz 2->Vert 3->Both", 3, 0, 0, 0, 1, FLIP),
             ("HighSpeedMode", "Is high speed mode:0->No 1->Yes", 1, 0, 0, 0, 1, HIGH_SPEED),
             ("Temperature", "Sensor temperature(degrees Celsius)", 1000, -500, 20, 0, 0, TEMPERATURE)]
        if self.cooler:
            c += [("TargetTemp", "Target temperature(cool camera only)", 30, -40, 0, 0, 1, TARGET_TEMP),
                  ("CoolerOn", "turn on/off cooler(cool camera only)", 1, 0, 0, 0, 1, COOLER_ON),
                  ("CoolPowerPerc", "cooler power percent", 100, 0, 0, 0, 0, COOLER_POWER)]
        return c

    # -- the SDK ----------------------------------------------------------------------------

    def ASIGetNumOfConnectedCameras(self):
        self._rec("ASIGetNumOfConnectedCameras")
        if not self.connected:
            self._polls_left -= 1
            if self._polls_left < 0:
                self.connected = True
        return 1 if self.connected else 0

    def ASIGetCameraProperty(self, prop, index):
        self._rec("ASIGetCameraProperty", prop, index)
        if index != 0 or not self.connected:
            return ERR_INVALID_INDEX
        prop.Name = self.name.encode()
        prop.CameraID = 0
        prop.MaxHeight, prop.MaxWidth = self.max_h, self.max_w
        prop.IsColorCam = 0
        prop.BayerPattern = 0
        for i, b in enumerate(self.bins):
            prop.SupportedBins[i] = b
        for i, f in enumerate((RAW8, RAW16, -1)):
            prop.SupportedVideoFormat[i] = f
        prop.PixelSize = 2.4
        prop.MechanicalShutter = 0
        prop.ST4Port = 1
        prop.IsCoolerCam = int(self.cooler)
        prop.IsUSB3Host = 1
        prop.IsUSB3Camera = 1
        prop.ElecPerADU = 0.24
        prop.BitDepth = 14
        prop.IsTriggerCam = 0
        return 0

    def ASIOpenCamera(self, cid):
        self._rec("ASIOpenCamera", cid)
        if cid != 0 or not self.connected:
            return ERR_INVALID_ID
        if self.fail_opens > 0:
            self.fail_opens -= 1
            return 16  # general error
        self.open = True
        return 0

    def ASIInitCamera(self, cid):
        self._rec("ASIInitCamera", cid)
        return ERR_REMOVED if self._gone() else 0

    def ASICloseCamera(self, cid):
        self._rec("ASICloseCamera", cid)
        self.open = False
        self._exp = None
        return 0

    def ASIGetNumOfControls(self, cid, num):
        self._rec("ASIGetNumOfControls", cid, num)
        if self._gone():
            return ERR_REMOVED
        num.value = len(self._controls())
        return 0

    def ASIGetControlCaps(self, cid, index, caps):
        self._rec("ASIGetControlCaps", cid, index, caps)
        if self._gone():
            return ERR_REMOVED
        name, desc, mx, mn, default, auto, writable, ctype = self._controls()[index]
        caps.Name, caps.Description = name.encode(), desc.encode()
        caps.MaxValue, caps.MinValue, caps.DefaultValue = mx, mn, default
        caps.IsAutoSupported, caps.IsWritable, caps.ControlType = auto, writable, ctype
        return 0

    def ASIGetControlValue(self, cid, ctype, value, auto):
        self._rec("ASIGetControlValue", cid, ctype, value, auto)
        if self._gone():
            return ERR_REMOVED
        value.value = int(round(self.temperature_c * 10)) if ctype == TEMPERATURE else self.values.get(ctype, 0)
        auto.value = 0
        return 0

    def ASISetControlValue(self, cid, ctype, value, auto):
        self._rec("ASISetControlValue", cid, ctype, value, auto)
        if self._gone():
            return ERR_REMOVED
        self.values[ctype] = int(value)
        return 0

    def ASIGetROIFormat(self, cid, w, h, b, t):
        self._rec("ASIGetROIFormat", cid, w, h, b, t)
        if self._gone():
            return ERR_REMOVED
        w.value, h.value, b.value, t.value = self.roi
        return 0

    def ASISetROIFormat(self, cid, w, h, b, t):
        self._rec("ASISetROIFormat", cid, w, h, b, t)
        if self._gone():
            return ERR_REMOVED
        self.roi = [w, h, b, t]
        return 0

    def ASIGetStartPos(self, cid, x, y):
        self._rec("ASIGetStartPos", cid, x, y)
        if self._gone():
            return ERR_REMOVED
        x.value, y.value = self.start_pos
        return 0

    def ASISetStartPos(self, cid, x, y):
        self._rec("ASISetStartPos", cid, x, y)
        if self._gone():
            return ERR_REMOVED
        self.start_pos = [x, y]
        return 0

    def ASIStartExposure(self, cid, is_dark):
        self._rec("ASIStartExposure", cid, is_dark)
        if self._gone():
            return ERR_REMOVED
        k = self.exposures
        self.exposures += 1
        if not self.real_time:
            self.t_ns += self.start_call_ns // 2
        now = self.clock()
        self._exp = {"k": k, "start": now, "end": now + self.values[EXPOSURE] * 1000 + 50_000_000,
                     "what": self.script.get(k)}
        if not self.real_time:
            self.t_ns += self.start_call_ns - self.start_call_ns // 2
        return 0

    def ASIStopExposure(self, cid):
        self._rec("ASIStopExposure", cid)
        self._exp = None
        return ERR_REMOVED if self._gone() else 0

    def ASIGetExpStatus(self, cid, status):
        self._rec("ASIGetExpStatus", cid, status)
        if self._gone():
            return ERR_REMOVED
        e = self._exp
        if e is None:
            status.value = EXP_IDLE
            return 0
        what = e["what"]
        if what == "unplug":
            self.connected = False
            self._polls_left = self.unplugged_polls
            self._exp = None
            return ERR_REMOVED
        if what == "timeout":
            status.value = EXP_WORKING
        elif self.clock() < e["end"]:
            status.value = EXP_WORKING
        else:
            status.value = EXP_FAILED if what == "fail" else EXP_SUCCESS
        return 0

    def ASIGetDataAfterExp(self, cid, buf, size):
        self._rec("ASIGetDataAfterExp", cid, buf, size)
        if self._gone():
            return ERR_REMOVED
        w, h, _, t = self.roi
        if size < w * h * (2 if t == RAW16 else 1):
            return 13  # buffer too small
        img = self.image(self._exp["k"] if self._exp else 0)
        data = img.astype("<u2").tobytes() if t == RAW16 else img.astype(np.uint8).tobytes()
        ctypes.memmove(buf, data, len(data))
        self._exp = None
        self.frames_read += 1
        return 0

    def image(self, k: int) -> np.ndarray:
        """Frame of exposure k: a flat 1000 + k with a gradient along rows (rows and columns tell apart)."""
        w, h = self.roi[0], self.roi[1]
        return (1000 + k + np.arange(h)[:, None] * 2 + np.arange(w)[None, :] % 7).astype(np.uint16)

    def ASIGetDroppedFrames(self, cid, n):
        self._rec("ASIGetDroppedFrames", cid, n)
        n.value = 0
        return 0
