"""Frame decoding: round trips through FITS, PNG and TIFF, luminance, and refusals."""

from __future__ import annotations

import gzip
import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from astropy.io import fits

from starfusion.errors import InputError
from starfusion.imageio import LoadedImage, as_image, read_image


def frame_u16(seed=0, shape=(60, 80)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 65536, shape, dtype=np.uint16)


def frame_u8(seed=0, shape=(60, 80)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def encode(ext: str, img: np.ndarray, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    assert ok
    return buf.tobytes()


def png_with_filters(img: np.ndarray, filters) -> bytes:
    """Grey PNG written here, one filter type per row (cycled), to exercise every decoder path."""
    h, w = img.shape
    bpp = img.dtype.itemsize
    raw = img.astype(">u2" if bpp == 2 else np.uint8).view(np.uint8).reshape(h, w * bpp).astype(np.int32)
    rows = []
    prev = np.zeros(w * bpp, np.int32)
    for r in range(h):
        f = filters[r % len(filters)]
        cur = raw[r]
        left = np.concatenate((np.zeros(bpp, np.int32), cur[:-bpp]))
        upleft = np.concatenate((np.zeros(bpp, np.int32), prev[:-bpp]))
        if f == 0:
            out = cur
        elif f == 1:
            out = cur - left
        elif f == 2:
            out = cur - prev
        elif f == 3:
            out = cur - (left + prev) // 2
        else:  # Paeth
            p = left + prev - upleft
            pa, pb, pc = np.abs(p - left), np.abs(p - prev), np.abs(p - upleft)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prev, upleft))
            out = cur - pred
        rows.append(bytes([f]) + (out % 256).astype(np.uint8).tobytes())
        prev = cur

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8 * bpp, 0, 0, 0, 0)
    idat = chunk(b"IDAT", zlib.compress(b"".join(rows)))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + idat + chunk(b"IEND", b"")


def fits_bytes(hdus) -> bytes:
    buf = io.BytesIO()
    fits.HDUList(hdus).writeto(buf)
    return buf.getvalue()


# ---------------------------------------------------------------- PNG


@pytest.mark.parametrize("img", [frame_u8(), frame_u16()], ids=["8-bit", "16-bit"])
def test_png_round_trip_opencv_written(img, tmp_path):
    data = encode(".png", img)
    path = tmp_path / "frame.png"
    path.write_bytes(data)
    for source in (data, path, str(path), io.BytesIO(data), open(path, "rb")):
        loaded = read_image(source)
        assert loaded.format == "png"
        assert loaded.pixels.dtype == np.float32 and loaded.pixels.shape == img.shape
        assert np.array_equal(loaded.pixels, img.astype(np.float32))
        assert loaded.bit_depth == img.dtype.itemsize * 8
        assert loaded.saturation_adu == float(np.iinfo(img.dtype).max)
    assert read_image(path).source == str(path)
    assert read_image(data, name="cam0 frame 12").source == "cam0 frame 12"


@pytest.mark.parametrize("filters", [(0,), (1,), (2,), (0, 1, 2, 2, 1), (2, 2, 2, 0), (3,), (4,), (0, 1, 2, 3, 4)])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_png_every_filter_type_decodes_identically(filters, dtype):
    img = (frame_u16(3) if dtype == np.uint16 else frame_u8(3)).astype(dtype)
    data = png_with_filters(img, filters)
    # libpng agrees with the hand-made file, and so does read_image (own decoder or OpenCV).
    assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), img)
    assert np.array_equal(read_image(data).pixels, img.astype(np.float32))


def test_png_rgb_becomes_rec709_luminance():
    rgb = np.zeros((4, 6, 3), np.uint16)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 1000, 2000, 40000  # R, G, B
    data = encode(".png", rgb[..., ::-1])  # OpenCV writes B, G, R order
    loaded = read_image(data)
    assert loaded.pixels.shape == (4, 6)
    assert np.allclose(loaded.pixels, 0.2126 * 1000 + 0.7152 * 2000 + 0.0722 * 40000, rtol=1e-6)
    rgba = np.dstack((rgb[..., ::-1], np.full((4, 6), 7, np.uint16)))
    assert np.allclose(read_image(encode(".png", rgba)).pixels, loaded.pixels)


def test_as_image_rgb_and_validation():
    rgb = np.zeros((3, 5, 3), np.uint8)
    rgb[..., 0] = 200  # red
    img = as_image(rgb)
    assert img.format == "array" and np.allclose(img.pixels, 0.2126 * 200)
    assert img.saturation_adu == 255
    assert as_image(np.ones((2, 3), np.float64)).saturation_adu is None
    for bad in (np.zeros(5), np.zeros((2, 3, 5)), np.zeros((0, 4)), np.array([["x"]]), np.full((3, 3), np.nan)):
        with pytest.raises(InputError):
            as_image(bad)


def test_low_bits_unused_lower_the_saturation_level():
    # A 14-bit sensor written as 16-bit: every value a multiple of 4, so full scale is 65532.
    img = (frame_u16(1) >> 2) << 2
    assert read_image(encode(".png", img)).saturation_adu == 65532
    assert read_image(encode(".tiff", (img >> 2) << 2)).saturation_adu == 65532
    assert as_image((img >> 4) << 4).saturation_adu == 65520
    assert as_image(np.zeros((3, 3), np.uint16)).saturation_adu == 65535


# ---------------------------------------------------------------- TIFF


@pytest.mark.parametrize("compression", [1, 5, 8], ids=["none", "lzw", "deflate"])
@pytest.mark.parametrize("img", [frame_u8(), frame_u16()], ids=["8-bit", "16-bit"])
def test_tiff_round_trip(img, compression, tmp_path):
    data = encode(".tiff", img, [cv2.IMWRITE_TIFF_COMPRESSION, compression])
    (tmp_path / "f.tif").write_bytes(data)
    loaded = read_image(tmp_path / "f.tif")
    assert loaded.format == "tiff" and loaded.bit_depth == img.dtype.itemsize * 8
    assert np.array_equal(loaded.pixels, img.astype(np.float32))


def test_tiff_float32():
    img = np.random.default_rng(2).normal(100, 5, (20, 30)).astype(np.float32)
    loaded = read_image(encode(".tiff", img))
    assert np.array_equal(loaded.pixels, img) and loaded.saturation_adu is None and loaded.bit_depth == 32


# ---------------------------------------------------------------- FITS


def test_fits_uint16_round_trip_bzero(tmp_path):
    img = frame_u16()
    data = fits_bytes([fits.PrimaryHDU(img)])
    hdr = fits.getheader(io.BytesIO(data))
    assert hdr["BITPIX"] == 16 and hdr["BZERO"] == 32768
    path = tmp_path / "f.fits"
    path.write_bytes(data)
    loaded = read_image(path)
    assert loaded.format == "fits" and loaded.bit_depth == 16
    assert np.array_equal(loaded.pixels, img.astype(np.float32))
    assert loaded.saturation_adu == 65535
    gz = tmp_path / "f.fits.gz"
    gz.write_bytes(gzip.compress(data))
    assert np.array_equal(read_image(gz).pixels, loaded.pixels)


def test_fits_bscale_bzero_blank_as_astropy():
    raw = np.random.default_rng(4).integers(-300, 300, (10, 12)).astype(np.int16)
    hdu = fits.PrimaryHDU(raw)
    hdu.header["BSCALE"] = 0.5
    hdu.header["BZERO"] = 1000.0
    hdu.header["BLANK"] = -300
    data = fits_bytes([hdu])
    with fits.open(io.BytesIO(data)) as ref:
        expected = ref[0].data.astype(np.float32)  # astropy applies scaling and BLANK
    loaded = read_image(data)
    assert np.allclose(loaded.pixels, expected, equal_nan=True, rtol=0, atol=1e-3)
    assert np.array_equal(np.isnan(loaded.pixels), raw == -300)
    assert loaded.saturation_adu == pytest.approx(1000.0 + 0.5 * 32767)


def test_fits_float_first_2d_hdu_and_saturate_card():
    img = np.random.default_rng(5).normal(0, 1, (8, 9)).astype(np.float32)
    img[0, 0] = np.nan
    ext = fits.ImageHDU(img)
    ext.header["SATURATE"] = 50000.0
    data = fits_bytes([fits.PrimaryHDU(), fits.BinTableHDU.from_columns([fits.Column("a", "E", array=[1.0])]), ext])
    loaded = read_image(data)
    assert np.array_equal(loaded.pixels, img, equal_nan=True)
    assert loaded.saturation_adu == 50000.0 and loaded.bit_depth == 32
    squeezed = read_image(fits_bytes([fits.PrimaryHDU(img[None, :, :])]))
    assert squeezed.pixels.shape == (8, 9)


def test_fits_without_a_2d_image_is_refused():
    cube = fits_bytes([fits.PrimaryHDU(np.zeros((3, 4, 5), np.float32))])
    with pytest.raises(InputError, match="no HDU with 2-D image data"):
        read_image(cube)
    with pytest.raises(InputError, match="no HDU"):
        read_image(fits_bytes([fits.PrimaryHDU()]))


# ---------------------------------------------------------------- refusals


def _corrupt(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    for i in range(at, min(at + 64, len(b))):
        b[i] ^= 0x5A
    return bytes(b)


@pytest.mark.parametrize(
    "make",
    [
        lambda: b"",
        lambda: b"hello, not an image",
        lambda: encode(".png", frame_u16())[:200],
        lambda: encode(".png", frame_u16())[:-20],
        lambda: _corrupt(encode(".png", frame_u16()), 100),
        lambda: _corrupt(encode(".png", frame_u16()), 10),
        lambda: encode(".png", np.dstack([frame_u8()] * 3))[:300],
        lambda: encode(".tiff", frame_u16())[:300],
        lambda: encode(".tiff", frame_u16(), [cv2.IMWRITE_TIFF_COMPRESSION, 1])[:-4000],
        lambda: b"II*\x00" + b"\x00" * 40,
        lambda: fits_bytes([fits.PrimaryHDU(frame_u16())])[:4000],
        lambda: fits_bytes([fits.PrimaryHDU(frame_u16())])[:100],
        lambda: gzip.compress(fits_bytes([fits.PrimaryHDU(frame_u16())]))[:500],
        lambda: encode(".jpg", frame_u8()),
        lambda: encode(".bmp", frame_u8()),
    ],
    ids=["empty", "text", "png-head-only", "png-truncated", "png-corrupt-data", "png-corrupt-header",
         "png-rgb-truncated", "tiff-truncated", "tiff-short-strips", "tiff-garbage", "fits-truncated",
         "fits-header-cut", "gzip-truncated", "jpeg", "bmp"],
)
def test_bad_files_raise_input_error(make, capfd):
    with pytest.raises(InputError) as info:
        read_image(make(), name="frame-17")
    msg = str(info.value)
    assert "frame-17" in msg and "pass a FITS, PNG or TIFF file with a 2-D image" in msg
    assert "Traceback" not in capfd.readouterr().err


def test_missing_path_directory_text_file_and_wrong_type(tmp_path):
    with pytest.raises(InputError, match="cannot be read"):
        read_image(tmp_path / "nope.png")
    with pytest.raises(InputError, match="directory"):
        read_image(tmp_path)
    (tmp_path / "t.txt").write_text("x")
    with open(tmp_path / "t.txt") as text:
        with pytest.raises(InputError, match="text mode"):
            read_image(text)
    with pytest.raises(InputError, match="pass a path"):
        read_image(12345)


def test_loaded_image_is_frozen():
    img = read_image(encode(".png", frame_u8()))
    assert isinstance(img, LoadedImage) and img.width_px == 80 and img.height_px == 60
    with pytest.raises(AttributeError):
        img.bit_depth = 12  # type: ignore[misc]
