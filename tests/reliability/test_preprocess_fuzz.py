"""Property-based fuzzing of preprocessing: any frame, any boxes, any camera give either a valid
network batch or a PoselectrError - never another exception, never a NaN crop."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from runtime.errors import PoselectrError
from runtime.intrinsics import CameraIntrinsics
from runtime.metadata import ModelMetadata, ObjectInfo
from runtime.preprocess import Preprocessor

# weighted towards what is accepted, so that a good share of the cases reach the crops
DTYPES = [np.uint8] * 4 + [np.uint16, np.float32, np.float64] * 2 + [
    np.int8, np.int16, np.int32, np.uint32, np.int64, np.float16, np.bool_, np.complex64]
OBJ = ObjectInfo(1, "block", 0.1, False, (-0.05,) * 3, (0.1,) * 3)


@st.composite
def frames(draw):
    dtype = np.dtype(draw(st.sampled_from(DTYPES)))
    ndim = draw(st.sampled_from([3] * 6 + [2, 2, 1, 4]))
    side = st.sampled_from(list(range(1, 25)) + [0])
    h, w = draw(side), draw(side)
    channels = draw(st.sampled_from([3, 3, 3, 3, 1, 4, 4, 2, 5]))
    shape = {1: (w,), 2: (h, w), 3: (h, w, channels), 4: (1, h, w, 3)}[ndim]
    elements = None  # hypothesis' default for integer dtypes: the whole range
    if dtype.kind == "f":
        width = dtype.itemsize * 8
        # mostly the valid [0, 1] range, sometimes anything (out of range, NaN, inf)
        elements = (st.floats(0.0, 1.0, width=width) if draw(st.integers(0, 3)) else
                    st.floats(width=width, allow_nan=True, allow_infinity=True))
    image = draw(arrays(dtype, shape, elements=elements))
    # the layouts real callers hand over: mirrored (negative strides), cropped views, Fortran
    view = draw(st.sampled_from(["plain", "plain", "mirror", "flip", "fortran", "step"]))
    if view == "mirror" and image.ndim >= 2:
        image = image[:, ::-1]
    elif view == "flip":
        image = image[::-1]
    elif view == "fortran":
        image = np.asfortranarray(image)
    elif view == "step" and image.ndim >= 2:
        image = image[::2, ::2]
    return image


wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**9, 10**9),
                 st.floats(-1e-300, 1e-300))


@st.composite
def boxes(draw, height, width):
    if draw(st.integers(0, 5)) == 0:
        return None  # one whole-frame crop
    out = []
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.integers(0, 9))
        if kind < 7:  # a box near or on the frame, possibly reaching past its edge
            out.append((draw(st.floats(-20, width + 5)), draw(st.floats(-20, height + 5)),
                        draw(st.floats(0, 60)), draw(st.floats(0, 60))))
        elif kind < 9:
            out.append(tuple(draw(wild) for _ in range(4)))
        else:  # not a box at all
            out.append(draw(st.sampled_from([None, "1,2,3,4", (1, 2, 3), (1, 2, 3, 4, 5), 7])))
    return out


@st.composite
def cameras(draw, height, width):
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return None
    if kind == 1 or not (height and width):  # any size: often another aspect ratio
        w, h = draw(st.integers(1, 40)), draw(st.integers(1, 40))
    else:  # this frame's size, or a multiple of it (the camera's other resolution)
        k = draw(st.sampled_from([1, 1, 2, 3]))
        w, h = width * k, height * k
    dist = draw(st.sampled_from([[], [0.0] * 5, [-0.3, 0.1, 0.001, -0.002, 0.0], [0.5, -0.2, 0, 0]]))
    f = draw(st.floats(1.0, 200.0))
    return CameraIntrinsics(K=[[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1]], dist=dist,
                            width=w, height=h)


@st.composite
def cases(draw):
    image = draw(frames())
    h, w = (image.shape + (0, 0))[:2] if image.ndim >= 2 else (0, 0)
    return image, draw(boxes(h, w)), draw(cameras(h, w))


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=cases(), size=st.sampled_from([8, 16, 32]), crop_scale=st.floats(0.5, 3.0),
       colour=st.sampled_from(["RGB", "BGR"]))
def test_preprocessing_gives_a_valid_batch_or_a_poselectr_error(case, size, crop_scale, colour):
    image, boxes, camera = case
    meta = ModelMetadata(input_size=size, objects=(OBJ,), crop_scale=crop_scale, colour=colour)
    pre = Preprocessor(meta, camera)
    try:
        batch, squares, frame = pre(image, boxes)
    except PoselectrError as e:
        assert str(e) and "\n" not in str(e)  # one line, for the CLI
        event(f"refused: {type(e).__name__}")
        return
    event("batch")
    n = 1 if boxes is None else len(boxes)
    assert batch.shape == (n, 3, size, size) and batch.dtype == np.float32
    assert np.all(np.isfinite(batch))
    # every value is a normalized pixel in [0, 255]: nothing wrapped, nothing from garbage
    # (mean/std are per channel of the model's input, in its colour order)
    mean, std = np.array(meta.mean), np.array(meta.std)
    lo = ((0.0 - mean) / std).reshape(1, 3, 1, 1)
    hi = ((1.0 - mean) / std).reshape(1, 3, 1, 1)
    assert np.all(batch >= lo - 1e-5) and np.all(batch <= hi + 1e-5)
    assert squares.shape == (n, 3) and np.all(np.isfinite(squares)) and np.all(squares[:, 2] > 0)
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[:2] == image.shape[:2]


@settings(max_examples=150, deadline=None)
@given(image=arrays(np.uint8, st.tuples(st.integers(1, 20), st.integers(1, 20), st.just(3))),
       value=st.floats(0.0, 1.0))
def test_float_and_uint16_frames_match_the_uint8_frame_they_scale_to(image, value):
    """The scaling rules of the module docstring, on any frame: float in [0, 1] x 255 rounded,
    uint16 x 255/65535 (rounded)."""
    meta = ModelMetadata(input_size=8, objects=(OBJ,))
    pre = Preprocessor(meta)
    ref = pre.prepare_frame(image)
    as_float = image.astype(np.float64) / 255.0
    np.testing.assert_array_equal(pre.prepare_frame(as_float), ref)
    np.testing.assert_array_equal(pre.prepare_frame(as_float.astype(np.float32)), ref)
    as_u16 = image.astype(np.uint16) * 257  # 255 -> 65535
    np.testing.assert_array_equal(pre.prepare_frame(as_u16), ref)
    flat = np.full(image.shape, value)
    assume(abs(value * 255 - np.floor(value * 255) - 0.5) > 1e-6)  # ties round half to even
    assert int(pre.prepare_frame(flat)[0, 0, 0]) == int(round(value * 255))
