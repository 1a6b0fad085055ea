"""The plug-in's pure-Python pixel and layer conversions, against numpy references."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gimp_plugin.dhi import pixels

pixel_bytes = st.integers(1, 300).flatmap(
    lambda n: st.tuples(st.just(n), st.binary(min_size=n, max_size=n))
)


def ref_on_white(colour: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    c = colour.astype(np.int64)
    a = alpha.astype(np.int64)[..., None] if colour.ndim > alpha.ndim else alpha.astype(np.int64)
    return (255 - ((255 - c) * a + 127) // 255).astype(np.uint8)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 200), st.data())
def test_gray_alpha_on_white_matches_numpy(n, data):
    raw = data.draw(st.binary(min_size=2 * n, max_size=2 * n))
    arr = np.frombuffer(raw, np.uint8).reshape(n, 2)
    got = np.frombuffer(pixels.composite_on_white(raw, 2), np.uint8)
    assert np.array_equal(got, ref_on_white(arr[:, 0], arr[:, 1]))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 120), st.data())
def test_rgba_on_white_matches_numpy(n, data):
    raw = data.draw(st.binary(min_size=4 * n, max_size=4 * n))
    arr = np.frombuffer(raw, np.uint8).reshape(n, 4)
    got = np.frombuffer(pixels.composite_on_white(raw, 4), np.uint8).reshape(n, 3)
    assert np.array_equal(got, ref_on_white(arr[:, :3], arr[:, 3]))


def test_on_white_extremes():
    # transparent black is paper; opaque black is ink; half-transparent black is mid grey
    raw = bytes([0, 0, 0, 255, 0, 128, 200, 255])
    assert pixels.composite_on_white(raw, 2) == bytes([255, 0, 127, 200])


def test_opaque_fast_path_is_identical():
    rgba = bytes([10, 20, 30, 255, 40, 50, 60, 255])
    assert pixels.composite_on_white(rgba, 4) == bytes([10, 20, 30, 40, 50, 60])


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 150), st.data())
def test_mask_multiplies_alpha_only(n, data):
    raw = data.draw(st.binary(min_size=4 * n, max_size=4 * n))
    mask = data.draw(st.binary(min_size=n, max_size=n))
    arr = np.frombuffer(raw, np.uint8).reshape(n, 4)
    got = np.frombuffer(pixels.apply_mask(raw, 4, mask), np.uint8).reshape(n, 4)
    m = np.frombuffer(mask, np.uint8).astype(np.int64)
    assert np.array_equal(got[:, :3], arr[:, :3])
    assert np.array_equal(got[:, 3], ((arr[:, 3].astype(np.int64) * m + 127) // 255))


def test_full_mask_is_a_no_op_and_empty_mask_clears():
    raw = bytes([1, 2, 3, 200])
    assert pixels.apply_mask(raw, 4, b"\xff") == raw
    assert pixels.apply_mask(raw, 4, b"\x00") == bytes([1, 2, 3, 0])


@given(st.binary(min_size=1, max_size=500))
def test_ink_layer_over_white_gives_back_the_grey(gray):
    """The layer we insert (black ink, alpha = darkness) laid over white is the daemon's grey."""
    ya = pixels.gray_to_ink(gray)
    assert pixels.composite_on_white(ya, 2) == gray
    rgba = pixels.gray_to_ink_rgba(gray)
    assert pixels.composite_on_white(rgba, 4) == bytes(np.repeat(np.frombuffer(gray, np.uint8), 3))


def test_interleave_round_trip_and_errors():
    planes = [b"ab", b"cd", b"ef"]
    packed = pixels.interleave(planes)
    assert packed == b"acebdf"
    assert pixels.deinterleave(packed, 3) == planes
    with pytest.raises(ValueError, match="whole number"):
        pixels.deinterleave(b"abcd", 3)
    with pytest.raises(ValueError, match="length"):
        pixels.interleave([b"a", b"bc"])
    with pytest.raises(ValueError, match="channels"):
        pixels.composite_on_white(b"abc", 3)


def test_rgb_and_gray_to_alpha_forms():
    assert pixels.rgb_to_rgba(b"\x01\x02\x03") == b"\x01\x02\x03\xff"
    assert pixels.gray_to_gray_alpha(b"\x07\x08", 9) == b"\x07\x09\x08\x09"


def test_size_check_refuses_huge_layers_with_advice():
    pixels.check_size(8192, 8192, 64 * 1024 * 1024)
    with pytest.raises(pixels.SizeError) as err:
        pixels.check_size(30000, 30000, 64 * 1024 * 1024)
    msg = str(err.value)
    assert "30000×30000" in msg and "900.0 megapixels" in msg and "Rectangle Select" in msg
    with pytest.raises(pixels.SizeError, match="empty"):
        pixels.check_size(0, 10, 100)
    with pytest.raises(pixels.SizeError, match="a side"):
        pixels.check_size(5000, 10, 10**9, max_side=4096)


def test_region_places_selection_on_the_canvas():
    r = pixels.Region(x=10, y=20, width=30, height=40, offset_x=-5, offset_y=7)
    assert (r.image_x, r.image_y, r.pixels) == (5, 27, 1200)
    assert r.describe() == "30×40 at (5, 27)"


def test_polyline_to_gimp_control_points():
    pts, closed = pixels.polyline_controlpoints([[0, 0], [10, 0]], dx=1.5, dy=2.5)
    assert not closed and pts == [1.5, 2.5] * 3 + [11.5, 2.5] * 3
    pts, closed = pixels.polyline_controlpoints([[0, 0], [4, 0], [4, 4], [0, 0]])
    assert closed and len(pts) == 3 * 6  # the repeated end point is dropped


def test_layer_name_reads_like_the_issue():
    assert (
        pixels.hatch_layer_name(135, 40, "", "dm", 0)
        == "Hatching (az 135°, el 40°, texture default, DM, seed 0)"
    )
    long_name = pixels.hatch_layer_name(10, 5, "/home/me/" + "x" * 80, "se", 3)
    assert "…" in long_name and len(long_name) < 100


def test_ink_fraction():
    assert pixels.ink_fraction(bytes([0, 255, 10, 200])) == 0.5
    assert pixels.ink_fraction(b"") == 0.0


def test_megapixel_conversion_is_exact():
    """A 1024² layer through the LUT path equals numpy (no fast path: alpha varies)."""
    rng = np.random.default_rng(0)
    ya = rng.integers(0, 256, (1024 * 1024, 2), dtype=np.uint8)
    got = np.frombuffer(pixels.composite_on_white(ya.tobytes(), 2), np.uint8)
    assert np.array_equal(got, ref_on_white(ya[:, 0], ya[:, 1]))


def test_neutral_rgba_to_gray_alpha():
    assert pixels.neutral_rgba_to_gray_alpha(bytes([5, 5, 5, 9, 0, 0, 0, 255])) == bytes(
        [5, 9, 0, 255]
    )
    assert pixels.neutral_rgba_to_gray_alpha(bytes([5, 6, 5, 9])) is None


def test_reorder_float_channels_moves_whole_items():
    import struct

    data = struct.pack("<6f", 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    out = pixels.reorder_channels(data, 3, [2, 1, 0], itemsize=4)
    assert struct.unpack("<6f", out) == struct.unpack(
        "<6f", struct.pack("<6f", 0.3, 0.2, 0.1, 0.6, 0.5, 0.4)
    )
    with pytest.raises(ValueError, match="does not exist"):
        pixels.reorder_channels(data, 3, [3], itemsize=4)


@pytest.mark.parametrize("encoding", ["RGB u16", "R'G'B'A u16", "Y u16", "Y'A u16"])
def test_u16_round_trips_through_u8(encoding):
    channels, linear = pixels.NATIVE_U16[encoding]
    u8 = bytes(range(256)) * channels
    back, got_channels = pixels.u16_to_u8(pixels.u8_to_u16(u8, encoding), encoding)
    assert got_channels == channels and back == u8


def test_u16_linear_uses_the_srgb_curve_but_alpha_does_not():
    import struct

    # linear mid-grey 0.5 is perceptual 188/255; alpha 0.5 stays 128
    data = struct.pack("=HH", 32768, 32768)
    out, _ = pixels.u16_to_u8(data, "YA u16")
    assert out == bytes([188, 128])
    out, _ = pixels.u16_to_u8(data, "Y'A u16")
    assert out == bytes([128, 128])
    assert abs(pixels.srgb_decode(pixels.srgb_encode(0.25)) - 0.25) < 1e-12


def test_read_and_write_plans():
    assert pixels.gimp_read_plan("R'G'B' u8", False) == ("R'G'B' u8", "u8")
    assert pixels.gimp_read_plan("RGBA u16", False) == ("RGBA u16", "u16")
    assert pixels.gimp_read_plan("RGBA float", False) == (pixels.FORMAT_RGBA, "babl")
    assert pixels.gimp_read_plan("", True) == (pixels.FORMAT_GRAY_ALPHA, "babl")
    ink = bytes([0, 0, 0, 200])
    assert pixels.gimp_write_plan("R'G'B'A u8", ink) == ("R'G'B'A u8", ink)
    assert pixels.gimp_write_plan("Y'A u8", ink) == ("Y'A u8", bytes([0, 200]))
    fmt, data = pixels.gimp_write_plan("RGBA u16", ink)
    assert fmt == "RGBA u16" and len(data) == 8
    assert pixels.gimp_write_plan("RGBA float", ink) == (pixels.FORMAT_RGBA, ink)
