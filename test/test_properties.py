"""Property-based (hypothesis): hostile PointCloud2 layouts and hostile point arrays.

- Codec: any message either decodes to a valid (N, 3) float32 array (N = width * height, or
  fewer with skip_nonfinite) whose values are the bytes at x's, y's and z's offsets, or raises
  CloudFormatError; nothing else escapes.
- Pipeline ('random', 'featnet', a few 'skd'): any array either gives finite keypoints, scores
  and unit descriptors, at most K of them, or raises ValueError for an array that is not
  (N, >= 3) or, with 'skd', holds too few points for its context network.

`SKD_PROPERTY_EXAMPLES=N` sets the examples: N for the codec, N // 10 for the random/featnet
pipeline and N // 200 for skd (a pipeline case costs 10-200 ms); bench:
scripts/property_bench.py. The suite default is small and deterministic (derandomized).
"""

import array
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from skd_ros.cloud import DATATYPES, CloudFormatError, read_points, xyz
from skd_ros.pipeline import Pipeline, PipelineConfig

BENCH = int(os.environ.get('SKD_PROPERTY_EXAMPLES', '0'))


def examples(default: int, bench_share: int = 1) -> settings:
    """Return the settings of one property: `default` examples, or BENCH // bench_share."""
    return settings(
        max_examples=BENCH // bench_share if BENCH else default,
        deadline=None,
        database=None,
        derandomize=not BENCH,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


@dataclass
class Field:
    name: Any
    offset: Any
    datatype: Any
    count: Any


@dataclass
class Cloud:
    """A duck-typed PointCloud2 (the codec reads attributes only)."""

    fields: list = field(default_factory=list)
    height: Any = 1
    width: Any = 0
    point_step: Any = 0
    row_step: Any = 0
    is_bigendian: Any = False
    data: Any = b''


HOSTILE = [float('nan'), float('inf'), float('-inf'), 1e38, -1e38, 3.4e38, 0.0, -0.0, 1e-45]
odd_int = st.one_of(
    st.integers(-3, 70), st.just(2**40), st.none(), st.floats(0, 10), st.booleans()
)
names = st.one_of(st.sampled_from(['x', 'y', 'z', 'intensity', 'ring', '']), st.text(max_size=3))
fields = st.lists(
    st.builds(
        Field,
        name=st.one_of(names, st.integers(0, 3)),
        offset=st.one_of(st.integers(-4, 64), odd_int),
        datatype=st.one_of(st.integers(-1, 12), odd_int),
        count=st.one_of(st.integers(-1, 4), odd_int),
    ),
    max_size=6,
)
xyz_fields = st.sampled_from([1, 2, 3, 4, 5, 6, 7, 8]).flatmap(
    lambda t: st.permutations([0, 1, 2]).map(
        lambda order, t=t: [Field(n, 4 * 2 * k, t, 1) for n, k in zip('xyz', order, strict=True)]
    )
)


def layout_end(layout: list[Field]) -> int:
    """Bytes a point needs for `layout` (0 when a field is not well formed)."""
    ends = [0]
    for f in layout:
        if isinstance(f.offset, int) and f.datatype in DATATYPES and isinstance(f.count, int):
            ends.append(f.offset + DATATYPES[f.datatype].itemsize * f.count)
    return max(ends)


@st.composite
def clouds(draw: st.DrawFn) -> Cloud:
    """Draw a message: consistent x, y, z with hostile values (half), or anything at all."""
    if draw(st.booleans()):
        layout = draw(xyz_fields)
        height, width = draw(st.integers(1, 3)), draw(st.integers(0, 40))
        point_step = draw(st.integers(layout_end(layout), layout_end(layout) + 8))
        row_step = draw(st.integers(point_step * width, point_step * width + 9))
        size = row_step * height + draw(st.integers(0, 9))
    else:
        layout = draw(st.one_of(fields, xyz_fields, xyz_fields.map(lambda f: f + [f[0]])))
        height = draw(st.one_of(st.integers(0, 3), odd_int))
        width = draw(st.one_of(st.integers(0, 40), odd_int))
        need = layout_end(layout)
        point_step = draw(st.one_of(st.integers(need, need + 8), st.integers(0, 48), odd_int))
        ints = all(isinstance(v, int) for v in (point_step, width))
        exact = point_step * width if ints else 0
        row_step = draw(st.one_of(st.just(exact), st.integers(exact, exact + 9), odd_int))
        size = row_step * height if all(isinstance(v, int) for v in (row_step, height)) else 0
        if not 0 <= size <= 20_000:  # a huge declared size: data of a few bytes
            size = 0
        size = max(0, draw(st.one_of(st.just(size), st.integers(size - 9, size + 9))))
    floats = draw(st.lists(st.sampled_from(HOSTILE), min_size=size // 4 + 1,
                           max_size=size // 4 + 1))  # fmt: skip
    raw = np.asarray(floats, np.float32).tobytes()[:size]
    if draw(st.booleans()):
        raw = draw(st.binary(min_size=size, max_size=size))
    wrap = draw(st.sampled_from(['bytes', 'bytes', 'bytearray', 'array', 'list', 'numpy', 'bad']))
    data = {
        'bytes': raw,
        'bytearray': bytearray(raw),
        'array': array.array('B', raw),
        'list': list(raw),
        'numpy': np.frombuffer(raw, np.uint8),
        'bad': draw(st.sampled_from([None, 'text', np.zeros(3, np.float32), [300, 1], 7])),
    }[wrap]
    bigendian = draw(st.one_of(st.booleans(), st.just(1)))
    return Cloud(layout, height, width, point_step, row_step, bigendian, data)


@examples(400)
@given(clouds(), st.booleans())
def test_codec_decodes_or_raises_cloud_format_error(msg, skip_nonfinite):
    try:
        points = xyz(msg, skip_nonfinite=skip_nonfinite)
    except CloudFormatError:
        event('CloudFormatError')
        return
    event('decoded')
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 3
    assert points.flags.c_contiguous
    total = msg.width * msg.height
    if skip_nonfinite:
        assert len(points) <= total and np.isfinite(points).all()
        return
    assert len(points) == total
    if total:  # the first point is the bytes at x's, y's and z's offsets
        table = read_points(msg)
        for i, name in enumerate('xyz'):
            with np.errstate(over='ignore'):
                expected = np.asarray(table[name][0], dtype=np.float32)
            np.testing.assert_array_equal(points[0, i], expected)


def test_datatypes_cover_point_field():
    assert sorted(DATATYPES) == list(range(1, 9))


coordinates = st.one_of(
    st.floats(width=32, allow_nan=True, allow_infinity=True),
    st.sampled_from(HOSTILE),
    st.floats(-100, 100, width=32),
)


@st.composite
def point_arrays(draw: st.DrawFn) -> np.ndarray:
    """(N, C) arrays: hostile values, duplicates, few points, odd shapes and dtypes."""
    n = draw(st.integers(0, 400))
    columns = draw(st.sampled_from([3, 3, 3, 4, 2, 1]))
    kind = draw(st.sampled_from(['spread', 'hostile', 'duplicate', 'huge', 'line']))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    points = rng.uniform(-30, 30, (n, columns))
    if kind == 'hostile' and n:
        values = draw(st.lists(coordinates, min_size=1, max_size=20))
        mask = rng.random(points.shape) < draw(st.floats(0, 1))
        points[mask] = rng.choice(values, int(mask.sum()))
    elif kind == 'duplicate' and n:
        points[:] = points[0]
    elif kind == 'huge':
        points *= 1e36
    elif kind == 'line':
        points[:, 1:] = 0.0
    dtype = draw(st.sampled_from([np.float32, np.float64, np.float16, np.int32]))
    with np.errstate(over='ignore', invalid='ignore'):
        return points.astype(dtype)


def assert_finite_keypoints_or_value_error(pipeline: Pipeline, points: np.ndarray, k: int):
    try:
        found = pipeline.run(points, k)
    except ValueError as error:  # its refusals: not (N, >= 3), or too few points for SKD
        wrong_shape = points.ndim != 2 or points.shape[1] < 3
        assert wrong_shape or 'need at least' in str(error), f'{error} on a {points.shape} array'
        event('ValueError')
        return
    event('keypoints' if len(found) else 'no keypoints')
    assert len(found) <= k
    assert found.xyz.shape == (len(found), 3) and found.descriptor.shape[0] == len(found)
    assert np.isfinite(found.xyz).all() and np.isfinite(found.score).all()
    assert np.isfinite(found.descriptor).all()
    if len(found):
        np.testing.assert_allclose(np.linalg.norm(found.descriptor, axis=1), 1.0, atol=1e-4)


PIPELINES: dict[str, Pipeline] = {}


def pipeline(detector: str) -> Pipeline:
    """One small pipeline per detector, built once (loading weights costs)."""
    if detector not in PIPELINES:
        PIPELINES[detector] = Pipeline(
            PipelineConfig(detector=detector, num_candidates=256, max_points=2048, voxel_size=0.5)
        )
    return PIPELINES[detector]


@examples(150, bench_share=10)
@given(point_arrays(), st.integers(1, 64), st.sampled_from(['random', 'featnet']))
def test_pipeline_gives_finite_keypoints_or_value_error(points, k, detector):
    assert_finite_keypoints_or_value_error(pipeline(detector), points, k)


@pytest.mark.parametrize('detector', ['skd'])
@examples(8, bench_share=200)
@given(points=point_arrays(), k=st.integers(1, 64))
def test_skd_pipeline_gives_finite_keypoints_or_value_error(detector, points, k):
    assert_finite_keypoints_or_value_error(pipeline(detector), points, k)
