"""skd_ros.cloud against PointCloud2 bytes packed by hand with ``struct``.

Messages are real rclpy (sensor_msgs) and rosbags message objects; the expected bytes and values
never come from the codec itself.
"""

import array
import math
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from skd_ros import cloud
from skd_ros.cloud import CloudFormatError, create_cloud, points_from_xyz, read_points, xyz

ROOT = Path(__file__).resolve().parents[1]
STORE = get_typestore(Stores.ROS2_JAZZY)
BagCloud = STORE.types['sensor_msgs/msg/PointCloud2']
BagField = STORE.types['sensor_msgs/msg/PointField']
BagHeader = STORE.types['std_msgs/msg/Header']
BagTime = STORE.types['builtin_interfaces/msg/Time']

STRUCT = {1: 'b', 2: 'B', 3: 'h', 4: 'H', 5: 'i', 6: 'I', 7: 'f', 8: 'd'}
VALUES = {
    1: [-128, 127, 0, -1],
    2: [0, 255, 1, 128],
    3: [-32768, 32767, 0, -2],
    4: [0, 65535, 1, 40000],
    5: [-(2**31), 2**31 - 1, 0, -7],
    6: [0, 2**32 - 1, 1, 3_000_000_000],
    7: [1.5, -2.25, 3.4028234663852886e38, 1.0e-45],
    8: [1 / 3, -1e300, 5e-324, 1_700_000_000.123456789],
}
JUNK = b'\xab'


def make_msg(flavour, fields, point_step, data, width, height=1, row_step=None, bigendian=False):
    """Build a PointCloud2 of the given flavour laid out exactly as told (no codec involved)."""
    row_step = width * point_step if row_step is None else row_step
    if flavour == 'rclpy':
        return PointCloud2(
            header=Header(frame_id='lidar'),
            height=height,
            width=width,
            fields=[PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
            is_bigendian=bigendian,
            point_step=point_step,
            row_step=row_step,
            data=array.array('B', bytes(data)),
            is_dense=True,
        )
    return BagCloud(
        header=BagHeader(stamp=BagTime(sec=1, nanosec=2), frame_id='lidar'),
        height=height,
        width=width,
        fields=[BagField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
        is_bigendian=bigendian,
        point_step=point_step,
        row_step=row_step,
        data=data if not isinstance(data, bytes) else np.frombuffer(data, np.uint8),
        is_dense=True,
    )


def as_float32(value):
    return struct.unpack('f', struct.pack('f', value))[0]


def field_tuples(msg):
    return [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]


@pytest.fixture(params=['rclpy', 'rosbags'])
def flavour(request):
    return request.param


@pytest.mark.parametrize('bigendian', [False, True])
@pytest.mark.parametrize('datatype', sorted(STRUCT))
def test_every_datatype_round_trip(flavour, datatype, bigendian):
    order, code, values = '>' if bigendian else '<', STRUCT[datatype], VALUES[datatype]
    size = struct.calcsize(code)
    point_step = 1 + size + 3  # 'v' unaligned at offset 1, 3 bytes of padding
    data = b''.join(
        struct.pack(order + 'B' + code, tag, v) + JUNK * 3 for tag, v in enumerate(values)
    )
    fields = [('tag', 0, cloud.UINT8, 1), ('v', 1, datatype, 1)]
    msg = make_msg(flavour, fields, point_step, data, len(values), bigendian=bigendian)

    points = read_points(msg)
    expected = [as_float32(v) for v in values] if datatype == cloud.FLOAT32 else values
    assert points['v'].tolist() == expected
    assert points['tag'].tolist() == list(range(len(values)))
    assert points.dtype['v'] == np.dtype(order + code)
    assert points.dtype.itemsize == point_step

    out = create_cloud(msg.header, points, msg_type=type(msg))
    packed = b''.join(struct.pack('<B' + code, tag, v) for tag, v in enumerate(values))
    assert bytes(out.data) == packed
    assert field_tuples(out) == fields
    assert (out.point_step, out.row_step, out.height, out.width) == (
        1 + size,
        (1 + size) * len(values),
        1,
        len(values),
    )
    assert out.is_bigendian is False


@pytest.mark.parametrize('bigendian', [False, True])
def test_count_greater_than_one(flavour, bigendian):
    order = '>' if bigendian else '<'
    rows = [((1.0, 2.0, 3.0), (-1, 2), 7), ((0.5, -0.5, 8.0), (32767, -32768), 255)]
    data = b''.join(struct.pack(order + '3f2hB', *n, *i, u) + JUNK * 3 for n, i, u in rows)
    fields = [('n', 0, cloud.FLOAT32, 3), ('i', 12, cloud.INT16, 2), ('u', 16, cloud.UINT8, 1)]
    msg = make_msg(flavour, fields, 20, data, len(rows), bigendian=bigendian)

    points = read_points(msg)
    assert points['n'].shape == (2, 3)
    assert points['n'].tolist() == [list(n) for n, _, _ in rows]
    assert points['i'].tolist() == [list(i) for _, i, _ in rows]
    assert points['u'].tolist() == [u for _, _, u in rows]

    out = create_cloud(msg.header, points, msg_type=type(msg))
    assert bytes(out.data) == b''.join(struct.pack('<3f2hB', *n, *i, u) for n, i, u in rows)
    assert field_tuples(out) == [
        ('n', 0, cloud.FLOAT32, 3),
        ('i', 12, cloud.INT16, 2),
        ('u', 16, cloud.UINT8, 1),
    ]


def test_organized_cloud_with_row_padding(flavour):
    height, width, point_step = 3, 4, 16
    row_step = width * point_step + 5
    rows = []
    for r in range(height):
        row = b''.join(
            struct.pack('<3fH', 10 * r + c, -r, c / 4, 100 * r + c) + JUNK * 2
            for c in range(width)
        )
        rows.append(row + JUNK * 5)
    fields = [
        ('x', 0, cloud.FLOAT32, 1),
        ('y', 4, cloud.FLOAT32, 1),
        ('z', 8, cloud.FLOAT32, 1),
        ('ring', 12, cloud.UINT16, 1),
    ]
    msg = make_msg(flavour, fields, point_step, b''.join(rows), width, height, row_step)

    points = read_points(msg)
    assert points.shape == (height * width,)
    assert points['ring'].tolist() == [100 * r + c for r in range(height) for c in range(width)]
    expected = [[10 * r + c, -r, c / 4] for r in range(height) for c in range(width)]
    assert points[['x', 'y', 'z']].tolist() == [tuple(p) for p in expected]
    got = xyz(msg)
    assert got.dtype == np.float32 and got.flags.c_contiguous
    assert got.tolist() == expected

    out = create_cloud(msg.header, points.reshape(height, width), msg_type=type(msg))
    assert (out.height, out.width, out.point_step, out.row_step) == (3, 4, 14, 56)
    assert bytes(out.data) == b''.join(
        struct.pack('<3fH', 10 * r + c, -r, c / 4, 100 * r + c)
        for r in range(height)
        for c in range(width)
    )


def test_rclpy_big_endian_padded_cloud():
    """Big-endian, padded point_step, int16 ring, float64 time and a count-3 field all decode."""
    # x y z f32 @0..11, 4 junk, time f64 @16, ring i16 @24, 2 junk, normal 3 x f32 @28, 4 junk.
    point_step = 44
    rows = [
        ((1.25, -2.5, 3.75), 1_700_000_000.000000001, -3, (0.0, 0.6, -0.8)),
        ((-100.5, 0.125, 1e-3), 1_700_000_000.099999999, 127, (1.0, 0.0, 0.0)),
        ((float('inf'), 2.0, -0.0), -0.5, -32768, (0.25, 0.5, 0.75)),
    ]
    data = b''.join(
        struct.pack('>3f', *p) + JUNK * 4 + struct.pack('>dh', t, ring) + JUNK * 2
        + struct.pack('>3f', *n) + JUNK * 4
        for p, t, ring, n in rows
    )  # fmt: skip
    msg = PointCloud2(
        header=Header(frame_id='velodyne'),
        height=1,
        width=len(rows),
        fields=[
            PointField(name='x', offset=0, datatype=PointField.FLOAT32, count=1),
            PointField(name='y', offset=4, datatype=PointField.FLOAT32, count=1),
            PointField(name='z', offset=8, datatype=PointField.FLOAT32, count=1),
            PointField(name='time', offset=16, datatype=PointField.FLOAT64, count=1),
            PointField(name='ring', offset=24, datatype=PointField.INT16, count=1),
            PointField(name='normal', offset=28, datatype=PointField.FLOAT32, count=3),
        ],
        is_bigendian=True,
        point_step=point_step,
        row_step=point_step * len(rows),
        data=data,
        is_dense=False,
    )
    points = read_points(msg)
    assert points['x'].tolist() == [as_float32(p[0]) for p, _, _, _ in rows]
    assert points['y'].tolist() == [as_float32(p[1]) for p, _, _, _ in rows]
    assert points['z'].tolist() == [as_float32(p[2]) for p, _, _, _ in rows]
    assert points['time'].tolist() == [t for _, t, _, _ in rows]
    assert points['ring'].tolist() == [ring for _, _, ring, _ in rows]
    assert points['normal'].tolist() == [[as_float32(v) for v in n] for _, _, _, n in rows]
    assert math.copysign(1.0, points['z'][2]) == -1.0  # -0.0 survives
    assert np.shares_memory(points, np.frombuffer(msg.data, np.uint8))  # a view, no copy
    assert xyz(msg).tolist() == [[as_float32(v) for v in p] for p, _, _, _ in rows]
    assert xyz(msg, skip_nonfinite=True).shape == (2, 3)


@pytest.mark.parametrize(
    'wrap', [bytes, bytearray, memoryview, lambda b: np.frombuffer(b, np.uint8), list]
)
def test_data_types_and_zero_copy(wrap):
    data = struct.pack('<4f', 1, 2, 3, 4)
    buffer = wrap(data)
    msg = make_msg('rosbags', [('x', 0, cloud.FLOAT32, 1)], 4, buffer, 4)
    points = read_points(msg)
    assert points['x'].tolist() == [1, 2, 3, 4]
    if wrap is not list:
        assert np.shares_memory(points, np.frombuffer(buffer, np.uint8))


def test_rclpy_data_is_a_writable_view():
    msg = make_msg('rclpy', [('x', 0, cloud.FLOAT32, 1)], 4, struct.pack('<2f', 1, 2), 2)
    points = read_points(msg)
    points['x'][1] = 5.0
    assert struct.unpack('<2f', bytes(msg.data)) == (1.0, 5.0)


def test_field_selection_and_nans():
    inf, nan = float('inf'), float('nan')
    # x y z intensity f32, normal 3 x f32, ring u16
    rows = [
        (0, 0, 0, 1, (0, 0, 1), 0),
        (nan, 0, 0, 1, (0, 0, 1), 1),
        (0, 0, 0, nan, (0, 0, 1), 2),
        (0, 0, 0, 1, (0, nan, 1), 3),
        (0, 0, inf, 1, (0, 0, 1), 4),
        (1, 2, 3, 1, (0, 0, 1), 5),
    ]
    data = b''.join(struct.pack('<4f3fH', *r[:4], *r[4], r[5]) for r in rows)
    fields = [
        ('x', 0, 7, 1),
        ('y', 4, 7, 1),
        ('z', 8, 7, 1),
        ('intensity', 12, 7, 1),
        ('normal', 16, 7, 3),
        ('ring', 28, 4, 1),
    ]
    msg = make_msg('rclpy', fields, 30, data, len(rows))

    assert read_points(msg, skip_nans=True)['ring'].tolist() == [0, 4, 5]
    subset = read_points(msg, ['ring', 'x', 'y', 'z'], skip_nans=True)
    assert subset.dtype.names == ('ring', 'x', 'y', 'z')
    assert subset['ring'].tolist() == [0, 2, 3, 4, 5]
    assert xyz(msg, skip_nonfinite=True).tolist() == [[0, 0, 0]] * 3 + [[1, 2, 3]]
    assert xyz(msg).shape == (6, 3)
    assert create_cloud(msg.header, read_points(msg)).is_dense is False
    assert create_cloud(msg.header, read_points(msg, skip_nans=True)).is_dense is True


@pytest.mark.parametrize(
    ('code', 'offsets', 'row'),
    [
        ('>dHdd', (0, 10, 18), lambda x, y, z: (x, 9, y, z)),
        ('>dddH', (0, 8, 16), lambda x, y, z: (x, y, z, 9)),
        ('<HfHff', (2, 8, 12), lambda x, y, z: (9, x, 9, y, z)),
    ],
)
def test_xyz_from_float64_and_non_adjacent_fields(code, offsets, row):
    """Covers both the adjacent (one strided copy) and the per-column path of xyz()."""
    rows = [(0.1, 0.2, 0.3), (1, 2, 3)]
    data = b''.join(struct.pack(code, *row(*p)) for p in rows)
    datatype = cloud.FLOAT64 if 'd' in code else cloud.FLOAT32
    fields = [(name, o, datatype, 1) for name, o in zip('xyz', offsets, strict=True)]
    msg = make_msg('rosbags', fields, struct.calcsize(code), data, 2, bigendian=code[0] == '>')
    got = xyz(msg)
    assert got.dtype == np.float32 and got.shape == (2, 3) and got.flags.c_contiguous
    assert got.tolist() == [[as_float32(v) for v in p] for p in rows]


def test_empty_clouds():
    assert read_points(PointCloud2()).shape == (0,)
    msg = make_msg('rclpy', [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)], 12, b'', 0)
    assert xyz(msg).shape == (0, 3)
    out = create_cloud(Header(), read_points(msg))
    assert (out.width, out.height, len(out.data), out.is_dense) == (0, 1, 0, True)


def test_cloud_dtype_layout():
    fields = [BagField(name='x', offset=4, datatype=7, count=1), PointField(name='n', count=2)]
    fields[1].offset, fields[1].datatype = 8, PointField.UINT16
    dtype = cloud.cloud_dtype(fields, 16, True)
    assert dtype.itemsize == 16
    assert dtype.fields['x'] == (np.dtype('>f4'), 4)
    assert dtype.fields['n'] == (np.dtype(('>u2', (2,))), 8)
    assert cloud.DATATYPES[cloud.FLOAT64] == np.dtype(np.float64)
    assert [cloud.INT8, cloud.FLOAT64] == [PointField.INT8, PointField.FLOAT64]


XYZ = [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)]


@pytest.mark.parametrize(
    ('changes', 'message'),
    [
        ({'data': bytes(35)}, r'data has 35 bytes, expected row_step 36 \* height 1 = 36'),
        ({'row_step': 24}, r'row_step 24 < width 3 \* point_step 12 = 36'),
        ({'fields': [('x', 10, 7, 1)]}, r"'x' at offset 10 with size 4 .* point_step 12"),
        ({'fields': [('n', 4, 7, 3)]}, r"'n' at offset 4 with size 12 bytes \(3 x float32\)"),
        ({'fields': [('x', -4, 7, 1)]}, r"'x' at offset -4"),
        ({'fields': [('x', 0, 9, 1)]}, r"'x' has unknown datatype 9"),
        ({'fields': [('x', 0, 0, 1)]}, r"'x' has unknown datatype 0"),
        ({'fields': [('x', 0, 7, 0)]}, r"'x' has count 0"),
        ({'fields': [('x', 0, 7, 1), ('x', 4, 7, 1)]}, r"duplicate field name 'x'"),
        ({'fields': [('', 0, 7, 1)]}, r'field 0 has an empty name'),
        ({'fields': [('x', None, 7, 1)]}, r"field 'x' offset is None"),
        ({'fields': [(3, 0, 7, 1)]}, r'field 0 has a name of type int'),
        ({'fields': None}, r'fields is not a sequence: NoneType'),
        ({'fields': [BagHeader(stamp=BagTime(0, 0), frame_id='')]}, r"field 0 has no .*'name'"),
        ({'point_step': 0, 'fields': []}, r'point_step is 0'),
        ({'height': -1}, r'negative size'),
        ({'width': 2.0}, r'width is 2.0, expected an integer'),
        ({'data': np.zeros(9, np.float32)}, r'array of float32, expected uint8'),
        ({'data': [0] * 35 + [300]}, r'list that is not bytes 0..255'),
        ({'data': 'abc'}, r'data of type str is not bytes-like'),
        ({'data': memoryview(array.array('f', [0] * 9))}, r'items of 4 bytes'),
    ],
)
def test_malformed_messages_raise_cloud_format_error(changes, message):
    layout = {'fields': XYZ, 'point_step': 12, 'width': 3, 'height': 1, 'data': bytes(36)}
    layout.update(changes)
    fields = layout.pop('fields')
    msg = make_msg('rosbags', [], layout.pop('point_step'), layout.pop('data'), **layout)
    msg.fields = (
        fields
        if fields is None
        else [f if not isinstance(f, tuple) else BagField(*f) for f in fields]
    )
    if 'row_step' not in changes:
        msg.row_step = 36
    with pytest.raises(CloudFormatError, match=message):
        read_points(msg)
    with pytest.raises(CloudFormatError, match=message):
        xyz(msg)


def test_rclpy_malformed_message_and_not_a_message():
    msg = make_msg('rclpy', XYZ, 12, bytes(36), 3)
    msg.fields[2].offset = 12
    with pytest.raises(CloudFormatError, match=r"'z' at offset 12 .* point_step 12"):
        read_points(msg)
    with pytest.raises(CloudFormatError, match=r"message has no attribute 'height'"):
        read_points(Header())


def test_xyz_and_field_selection_errors():
    msg = make_msg('rclpy', XYZ[:2], 12, bytes(36), 3)
    with pytest.raises(CloudFormatError, match=r"no field 'z' \(it has \['x', 'y'\]\)"):
        xyz(msg)
    with pytest.raises(CloudFormatError, match=r"fields \['q'\] not in the cloud"):
        read_points(msg, ['x', 'q'])
    msg = make_msg('rclpy', [('x', 0, 7, 3), ('y', 12, 7, 1), ('z', 16, 7, 1)], 20, bytes(60), 3)
    with pytest.raises(CloudFormatError, match=r"field 'x' has count 3, expected 1"):
        xyz(msg)


def test_create_cloud_default_flavour_and_field_types():
    pts = np.zeros(2, [('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('m', '>i4', (2, 2))])
    pts['x'] = pts['y'] = pts['z'] = 1
    pts['m'] = np.arange(8).reshape(2, 2, 2)
    out = create_cloud(Header(frame_id='f'), pts)
    assert type(out) is PointCloud2 and all(type(f) is PointField for f in out.fields)
    assert isinstance(out.data, array.array) and out.data.typecode == 'B'
    assert out.header.frame_id == 'f'
    assert field_tuples(out)[3] == ('m', 12, cloud.INT32, 4)
    assert bytes(out.data) == b''.join(
        struct.pack('<3f4i', 1, 1, 1, *range(4 * i, 4 * i + 4)) for i in range(2)
    )
    with pytest.raises(TypeError, match='pass field_type='):
        create_cloud(Header(), pts, msg_type=Header)


@pytest.mark.parametrize(
    ('points', 'message'),
    [
        (np.zeros(3, [('x', 'i8')]), r"'x' has dtype int64 which PointCloud2 cannot hold"),
        (np.zeros(3, [('b', '?')]), r"'b' has dtype bool"),
        (np.zeros(3, [('h', 'f2')]), r"'h' has dtype float16"),
        (np.zeros(3, [('s', [('a', 'f4')])]), r"'s' has dtype"),
        (np.zeros((3, 3)), r'1-D or 2-D structured array, got 2-D float64'),
        (np.zeros((1, 1, 1), [('x', 'f4')]), r'got 3-D'),
    ],
)
def test_create_cloud_rejects_what_pointcloud2_cannot_hold(points, message):
    with pytest.raises(CloudFormatError, match=message):
        create_cloud(Header(), points)


def test_points_from_xyz():
    pts = points_from_xyz(
        np.arange(12.0).reshape(2, 2, 3),
        intensity=np.ones((2, 2), np.float32),
        ring=np.array([[0, 1], [2, 3]], np.uint16),
        normal=np.zeros((2, 2, 3)),
    )
    assert pts.shape == (2, 2)
    assert pts.dtype.names == ('x', 'y', 'z', 'intensity', 'ring', 'normal')
    assert pts.dtype['x'] == np.float32 and pts.dtype['ring'] == np.uint16
    assert pts.dtype['normal'] == np.dtype((np.float64, (3,)))
    assert pts['z'].tolist() == [[2, 5], [8, 11]]
    with pytest.raises(CloudFormatError, match=r"'ring' has shape \(3,\), expected \(2,\)"):
        points_from_xyz(np.zeros((2, 3)), ring=np.zeros(3))
    with pytest.raises(CloudFormatError, match=r'xyz must have shape \(..., 3\), got \(4, 2\)'):
        points_from_xyz(np.zeros((4, 2)))


def test_rosbags_create_serialize_deserialize():
    rng = np.random.default_rng(1)
    pts = points_from_xyz(
        rng.normal(size=(50, 3)),
        intensity=rng.random(50, np.float32),
        ring=rng.integers(0, 64, 50).astype(np.uint16),
        time=rng.random(50),
    )
    header = BagHeader(stamp=BagTime(sec=5, nanosec=6), frame_id='os_lidar')
    out = create_cloud(header, pts, msg_type=BagCloud)
    assert type(out) is BagCloud and all(type(f) is BagField for f in out.fields)
    assert isinstance(out.data, np.ndarray) and out.data.dtype == np.uint8
    assert create_cloud(header, pts, msg_type=BagCloud, field_type=BagField).fields == out.fields

    raw = STORE.serialize_cdr(out, BagCloud.__msgtype__)
    back = STORE.deserialize_cdr(raw, BagCloud.__msgtype__)
    assert back.header.frame_id == 'os_lidar' and back.point_step == 26
    got = read_points(back)
    assert got.dtype.names == pts.dtype.names
    for name in pts.dtype.names:
        assert np.array_equal(got[name], pts[name])
    assert np.array_equal(xyz(back), np.stack([pts['x'], pts['y'], pts['z']], axis=1))


def test_rosbags_big_endian_through_cdr():
    data = struct.pack('>fih', 2.5, -9, 300) + JUNK * 2
    fields = [('x', 0, 7, 1), ('t', 4, 5, 1), ('r', 8, 3, 1)]
    msg = make_msg('rosbags', fields, 12, data, 1, bigendian=True)
    back = STORE.deserialize_cdr(
        STORE.serialize_cdr(msg, BagCloud.__msgtype__), BagCloud.__msgtype__
    )
    assert read_points(back).tolist() == [(2.5, -9, 300)]


def test_imports_without_rclpy():
    code = (
        'import sys\n'
        "for name in ('rclpy', 'sensor_msgs', 'std_msgs', 'builtin_interfaces', 'rosbags'):\n"
        '    sys.modules[name] = None\n'
        'import numpy as np\n'
        'import skd_ros.cloud as c\n'
        'pts = c.points_from_xyz(np.zeros((1, 3)))\n'
        'try:\n'
        '    c.create_cloud(None, pts)\n'
        'except ImportError as exc:\n'
        '    print(exc)\n'
    )
    result = subprocess.run(
        [sys.executable, '-c', code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert 'create_cloud needs msg_type=' in result.stdout
