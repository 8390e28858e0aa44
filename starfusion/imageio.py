"""Reading star-camera frames: FITS, PNG and TIFF files, bytes or numpy arrays.

Every reader returns a ``LoadedImage`` with float32 pixels in ADU, indexed
``[row, col]`` (pixel conventions: docs/conventions.md). Colour images are
reduced to luminance with the Rec. 709 weights (0.2126 R + 0.7152 G +
0.0722 B) applied to the stored values as they are: star cameras record
linear intensities, and no sRGB gamma is undone (a gamma-encoded consumer
image keeps its centroids but not its flux ratios).

Grey 8- and 16-bit PNGs whose rows use only the None/Sub/Up filters (what
OpenCV and most camera software write) are decoded here with numpy, because
inflating the zlib stream dominates PNG decoding and ``isal`` inflates about
three times faster than zlib; the result is bit-identical to libpng's. Other
PNGs (colour, palette, interlaced, Average/Paeth filters) go through OpenCV.
"""

from __future__ import annotations

import gzip
import io
import os
import struct
import sys
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from starfusion.errors import InputError

try:  # optional accelerator for PNG inflate; output is identical to zlib's
    from isal import isal_zlib as _inflater

    PNG_INFLATE_BACKEND = "isal"
except ImportError:  # pragma: no cover - depends on the environment
    _inflater = zlib
    PNG_INFLATE_BACKEND = "zlib"

_NATIVE_LITTLE_ENDIAN = sys.byteorder == "little"
_WHAT_TO_PASS = "pass a FITS, PNG or TIFF file with a 2-D image"
# Rec. 709 luminance weights, in OpenCV's B, G, R channel order.
_LUMA_BGR = (0.0722, 0.7152, 0.2126)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_OTHER_FORMATS = (
    (b"\xff\xd8\xff", "JPEG"),
    (b"BM", "BMP"),
    (b"GIF8", "GIF"),
    (b"\x00\x00\x00\x0cjP  ", "JPEG 2000"),
)


@dataclass(frozen=True)
class LoadedImage:
    """One decoded frame.

    pixels: float32 (H, W) in ADU, ``[row, col]``, (0, 0) the centre of the
    top-left pixel (docs/conventions.md). NaN marks undefined pixels (FITS
    BLANK or NaN values). bit_depth: bits per stored sample (8, 16, 32, 64).
    saturation_adu: the largest value the file can represent for integer
    data (lowered when the low bits of every pixel are zero, e.g. 65532 for
    a 14-bit sensor written as 16-bit; a FITS ``SATURATE`` card wins), None
    for floating-point data. source: file name or a description. format:
    "fits", "png", "tiff" or "array".
    """

    pixels: np.ndarray
    bit_depth: int
    saturation_adu: float | None
    source: str
    format: str

    @property
    def height_px(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def width_px(self) -> int:
        return int(self.pixels.shape[1])


def _fail(name: str, problem: str) -> InputError:
    return InputError(f"image {name}: {problem}; {_WHAT_TO_PASS}")


def read_image(source: str | os.PathLike | IO[bytes] | bytes, *, name: str | None = None) -> LoadedImage:
    """Decode a FITS, PNG or TIFF frame from a path, a binary file object or bytes.

    The format is recognised from the file's first bytes, not its name;
    gzip-compressed files are unpacked first. ``name`` labels the image in
    error messages (default: the path or the file object's name).
    Raises InputError for missing, empty, truncated, corrupt, unsupported or
    non-2-D files.
    """
    data, label = _read_bytes(source)
    name = label if name is None else str(name)
    if len(data) == 0:
        raise _fail(name, "is empty (0 bytes)")
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as exc:
            raise _fail(name, f"is a damaged or truncated gzip file ({exc})") from exc
        if len(data) == 0:
            raise _fail(name, "is an empty gzip file")
    if data[:6] == b"SIMPLE":
        return _read_fits(data, name)
    if data[:8] == _PNG_SIGNATURE:
        return _read_png(data, name)
    if data[:4] in _TIFF_MAGICS:
        return _read_with_opencv(data, name, "tiff")
    for magic, fmt in _OTHER_FORMATS:
        if data.startswith(magic):
            raise _fail(name, f"is a {fmt} file, which is not supported")
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        raise _fail(name, "is a WebP file, which is not supported")
    raise _fail(name, f"is not a recognised image format (starts with {bytes(data[:8])!r})")


def as_image(
    array: np.ndarray, *, source: str = "<array>", saturation_adu: float | None = None
) -> LoadedImage:
    """Wrap a numpy array as a ``LoadedImage`` after checking it.

    Accepts (H, W) integer or float arrays and (H, W, 3|4) RGB(A) arrays in
    R, G, B order (reduced to Rec. 709 luminance, alpha ignored).
    ``saturation_adu`` overrides the value derived from the dtype.
    """
    a = np.asarray(array)
    if a.dtype.kind not in "uif":
        raise InputError(f"image {source}: dtype {a.dtype} is not a number type; pass an integer or float array")
    if a.ndim == 3 and a.shape[2] in (3, 4):
        pixels = _luminance(a[:, :, 2::-1])  # R, G, B(, A) -> B, G, R
    elif a.ndim == 2:
        pixels = np.ascontiguousarray(a, dtype=np.float32)
    else:
        raise InputError(
            f"image {source}: array of shape {a.shape}; pass a 2-D (H, W) array or an (H, W, 3|4) RGB(A) array"
        )
    if pixels.size == 0:
        raise InputError(f"image {source}: array of shape {a.shape} is empty; pass a non-empty 2-D array")
    if a.dtype.kind == "f" and not np.isfinite(pixels).any():
        raise InputError(f"image {source}: no pixel is finite; pass an array with finite values")
    if saturation_adu is None and a.dtype.kind in "ui":
        saturation_adu = _integer_saturation(a) if a.ndim == 2 else float(np.iinfo(a.dtype).max)
    bit_depth = int(a.dtype.itemsize * 8)
    return LoadedImage(pixels, bit_depth, None if saturation_adu is None else float(saturation_adu), source, "array")


# ---------------------------------------------------------------- sources


def _read_bytes(source) -> tuple[bytes, str]:
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source), "<bytes>"
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        try:
            return path.read_bytes(), str(path)
        except IsADirectoryError as exc:
            raise _fail(str(path), "is a directory") from exc
        except OSError as exc:
            raise _fail(str(path), f"cannot be read ({exc.strerror or exc})") from exc
    if hasattr(source, "read"):
        label = str(getattr(source, "name", "<file object>"))
        try:
            data = source.read()
        except OSError as exc:
            raise _fail(label, f"cannot be read ({exc})") from exc
        if isinstance(data, str):
            raise InputError(f"image {label}: file object is open in text mode; open it with 'rb'")
        return bytes(data), label
    raise InputError(f"image source of type {type(source).__name__}: pass a path, a binary file object or bytes")


# ---------------------------------------------------------------- FITS


def _read_fits(data: bytes, name: str) -> LoadedImage:
    from astropy.io import fits

    try:
        with warnings.catch_warnings():
            # Header-verification chatter is not the caller's problem; damage raises below.
            warnings.simplefilter("ignore")
            with fits.open(io.BytesIO(data), memmap=False, do_not_scale_image_data=True) as hdul:
                for index, hdu in enumerate(hdul):
                    if not isinstance(hdu, (fits.PrimaryHDU, fits.ImageHDU, fits.CompImageHDU)):
                        continue
                    raw = hdu.data
                    if raw is None:
                        continue
                    raw = np.asarray(raw)
                    if raw.ndim > 2:
                        raw = raw.reshape([n for n in raw.shape if n != 1] or [1])
                    if raw.ndim != 2:
                        continue
                    return _fits_image(raw, hdu.header, name, index)
                shapes = [getattr(h, "shape", None) for h in hdul]
    except InputError:
        raise
    except Exception as exc:  # astropy raises OSError, TypeError, ValueError... for damaged files
        raise _fail(name, f"is a damaged or truncated FITS file ({type(exc).__name__}: {exc})") from exc
    raise _fail(name, f"has no HDU with 2-D image data (HDU shapes: {shapes})")


def _fits_image(raw: np.ndarray, header, name: str, index: int) -> LoadedImage:
    if raw.size == 0:
        raise _fail(name, f"HDU {index} holds an empty image")
    bscale = float(header.get("BSCALE", 1.0))
    bzero = float(header.get("BZERO", 0.0))
    bitpix = int(header.get("BITPIX", raw.dtype.itemsize * 8))
    if raw.dtype.kind in "ui":
        # float32 is exact for 16-bit data offset by an integer BZERO; otherwise go via float64.
        if bscale == 1.0 and bzero == int(bzero) and raw.dtype.itemsize <= 2:
            pixels = raw.astype(np.float32)
            if bzero:
                pixels += np.float32(bzero)
        else:
            pixels = (raw.astype(np.float64) * bscale + bzero).astype(np.float32)
        blank = header.get("BLANK")
        if blank is not None:
            pixels[raw == int(blank)] = np.nan
        sat_raw = _integer_saturation(raw)
        saturation = bzero + bscale * sat_raw if bscale > 0 else bzero + bscale * float(np.iinfo(raw.dtype).min)
    else:
        pixels = raw.astype(np.float32)
        if bscale != 1.0 or bzero != 0.0:
            pixels = (raw.astype(np.float64) * bscale + bzero).astype(np.float32)
        saturation = None
    if "SATURATE" in header:
        try:
            value = float(header["SATURATE"])
            if np.isfinite(value):
                saturation = value
        except (TypeError, ValueError):
            pass
    if not np.isfinite(pixels).any():
        raise _fail(name, f"HDU {index} has no finite pixel")
    return LoadedImage(np.ascontiguousarray(pixels), abs(bitpix), saturation, name, "fits")


# ---------------------------------------------------------------- PNG


def _read_png(data: bytes, name: str) -> LoadedImage:
    ihdr, idat = _png_structure(data, name)
    width, height, depth, colour, _, _, interlace = ihdr
    if colour == 0 and depth in (8, 16) and interlace == 0:
        fast = _decode_grey_png(idat, width, height, depth, name)
        if fast is not None:
            return _from_integer_array(fast, name, "png")
    return _read_with_opencv(data, name, "png")


def _png_structure(data: bytes, name: str):
    """Walk the chunks: the IHDR fields and the IDAT payloads; raises on truncation."""
    pos = 8
    ihdr = None
    idat: list[memoryview] = []
    view = memoryview(data)
    while True:
        if pos + 8 > len(data):
            raise _fail(name, "is a truncated PNG file (no IEND chunk)")
        length, ctype = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + length
        if end > len(data):
            raise _fail(name, f"is a truncated PNG file (chunk {ctype!r} runs past the end)")
        if ctype == b"IHDR":
            crc_ok = zlib.crc32(view[pos + 4 : pos + 8 + length]) == struct.unpack(">I", data[end - 4 : end])[0]
            if length != 13 or not crc_ok:
                raise _fail(name, "is a corrupt PNG file (bad IHDR chunk)")
            ihdr = struct.unpack(">IIBBBBB", data[pos + 8 : pos + 21])
        elif ctype == b"IDAT":
            # Chunk CRCs of IDAT are not checked: zlib's Adler-32 covers the pixel data.
            idat.append(view[pos + 8 : pos + 8 + length])
        elif ctype == b"IEND":
            break
        pos = end
    if ihdr is None or not idat:
        raise _fail(name, "is a corrupt PNG file (IHDR or IDAT missing)")
    if ihdr[0] == 0 or ihdr[1] == 0:
        raise _fail(name, f"is an empty PNG image ({ihdr[0]}x{ihdr[1]} px)")
    return ihdr, idat


def _decode_grey_png(idat, width: int, height: int, depth: int, name: str) -> np.ndarray | None:
    """Grey, non-interlaced PNG -> uint8/uint16 array; None when a row uses Average/Paeth."""
    bpp = depth // 8
    try:
        raw = _inflater.decompress(b"".join(idat))
    except Exception as exc:  # zlib.error / isal_zlib.error
        raise _fail(name, f"is a corrupt or truncated PNG file (compressed data: {exc})") from exc
    if len(raw) != height * (width * bpp + 1):
        raise _fail(name, f"is a corrupt PNG file ({len(raw)} bytes of pixel data for {width}x{height}x{depth}-bit)")
    rows = np.frombuffer(raw, np.uint8).reshape(height, width * bpp + 1)
    kinds = rows[:, 0]
    if kinds.max() > 2:
        return None
    # PNG samples are big-endian; the filters work byte by byte at equal offsets, so
    # unfiltering a byte-reversed view yields native-order samples directly.
    body = rows[:, 1:].reshape(height, width, bpp)
    if bpp == 2 and _NATIVE_LITTLE_ENDIAN:
        body = body[:, :, ::-1]
    out = np.empty((height, width, bpp), np.uint8)
    sub = kinds == 1
    if sub.all():
        _unfilter_sub(body, out)
    else:
        none = kinds == 0
        out[none] = body[none]
        if sub.any():
            tmp = np.empty((int(sub.sum()), width, bpp), np.uint8)
            _unfilter_sub(body[sub], tmp)
            out[sub] = tmp
        # Up rows add the decoded row above: cumulative sums over each run of Up rows.
        up_rows = np.flatnonzero(kinds == 2)
        if len(up_rows):
            breaks = np.flatnonzero(np.diff(up_rows) != 1)
            starts = np.concatenate(([up_rows[0]], up_rows[breaks + 1]))
            stops = np.concatenate((up_rows[breaks] + 1, [up_rows[-1] + 1]))
            for a, b in zip(starts.tolist(), stops.tolist()):
                run = np.cumsum(body[a:b], axis=0, dtype=np.uint8)
                if a > 0:
                    run += out[a - 1]
                out[a:b] = run
    if bpp == 1:
        return out.reshape(height, width)
    return out.view(np.uint16 if _NATIVE_LITTLE_ENDIAN else ">u2").reshape(height, width)


def _unfilter_sub(body: np.ndarray, out: np.ndarray) -> None:
    # Sub: each byte adds the byte one sample to its left, modulo 256 (uint8 accumulate wraps).
    for plane in range(body.shape[2]):
        np.cumsum(body[:, :, plane], axis=1, dtype=np.uint8, out=out[:, :, plane])


# ---------------------------------------------------------------- OpenCV (TIFF, other PNG)


def _read_with_opencv(data: bytes, name: str, fmt: str) -> LoadedImage:
    import cv2

    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise _fail(name, f"is a corrupt {fmt.upper()} file ({str(exc).strip().splitlines()[-1]})") from exc
    finally:
        cv2.utils.logging.setLogLevel(level)
    if decoded is None:
        raise _fail(name, f"is a corrupt, truncated or unsupported {fmt.upper()} file (OpenCV could not decode it)")
    if decoded.size == 0:
        raise _fail(name, f"is an empty {fmt.upper()} image")
    if decoded.ndim == 3:
        channels = decoded.shape[2]
        if channels in (3, 4):
            pixels = _luminance(decoded[:, :, :3])
        elif channels in (1, 2):  # grey (+ alpha)
            return _from_array_2d(decoded[:, :, 0], name, fmt)
        else:
            raise _fail(name, f"has {channels} channels per pixel")
        saturation = float(np.iinfo(decoded.dtype).max) if decoded.dtype.kind in "ui" else None
        return LoadedImage(pixels, decoded.dtype.itemsize * 8, saturation, name, fmt)
    if decoded.ndim != 2:
        raise _fail(name, f"decodes to an array of shape {decoded.shape}")
    return _from_array_2d(decoded, name, fmt)


def _from_array_2d(a: np.ndarray, name: str, fmt: str) -> LoadedImage:
    if a.dtype.kind in "ui":
        return _from_integer_array(np.ascontiguousarray(a), name, fmt)
    pixels = np.ascontiguousarray(a, dtype=np.float32)
    if not np.isfinite(pixels).any():
        raise _fail(name, "has no finite pixel")
    return LoadedImage(pixels, a.dtype.itemsize * 8, None, name, fmt)


def _from_integer_array(a: np.ndarray, name: str, fmt: str) -> LoadedImage:
    return LoadedImage(a.astype(np.float32), a.dtype.itemsize * 8, _integer_saturation(a), name, fmt)


def _luminance(bgr: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of a (H, W, 3) array in B, G, R order, float32."""
    f = bgr.astype(np.float32, copy=False)
    b, g, r = _LUMA_BGR
    return np.ascontiguousarray(np.float32(b) * f[:, :, 0] + np.float32(g) * f[:, :, 1] + np.float32(r) * f[:, :, 2])


def _integer_saturation(a: np.ndarray) -> float:
    """Largest representable value, with the low bits cleared that no pixel uses.

    Cameras with a 12- or 14-bit ADC often write 16-bit files shifted left, so
    a full pixel reads 65520 or 65532, not 65535.
    """
    info = np.iinfo(a.dtype)
    used = int(np.bitwise_or.reduce(a, axis=None)) & ((1 << (info.bits - (1 if info.min < 0 else 0))) - 1)
    if used == 0:
        return float(info.max)
    low_zero_bits = min((used & -used).bit_length() - 1, info.bits - 8)
    return float((info.max >> low_zero_bits) << low_zero_bits)
