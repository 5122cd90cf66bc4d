"""LiDAR models: beam layout, range, rate, mounting and the noise they add.

Angles follow the sensor frame (x forward, y left, z up): azimuth 0 looks forward and grows
counter-clockwise (towards +y); elevation is positive upwards. Column j fires at time
j / (n_azimuth * rate_hz) after the scan's stamp.

Spinning sensors: one elevation per beam; a revolution starts at azimuth 0 and sweeps
counter-clockwise, as KITTI's scans are cut facing forward. Rings are numbered from the lowest
beam (ring 0) up, as the Velodyne ROS driver does.

Non-repetitive sensors (`Rosette`, Livox-style): each laser traces a rosette, the sum of two
counter-rotating circles (the Risley-prism pattern), which never repeats because the two
frequencies are incommensurate; the pattern runs on across scans, so consecutive scans sample
different directions. The `ring` of a rosette point is its laser.
"""

from dataclasses import dataclass, replace

import numpy as np

from skd_ros.sim.config import SENSOR_NAMES, SimConfigError, check_choice, check_range


@dataclass(frozen=True)
class Rosette:
    """A rosette scan pattern.

    field_deg: full (horizontal, vertical) extent of the elliptical field, centred on +x.
    frequencies_hz: rates of the two counter-rotating prisms (incommensurate: no repetition).
    lasers: beams; laser k draws the same rosette turned by k / lasers of a turn about +x.
    """

    field_deg: tuple[float, float]
    frequencies_hz: tuple[float, float]
    lasers: int

    def angles(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Elevation and azimuth (rad), each (lasers, len(t)), at times `t` (s)."""
        a1 = 2.0 * np.pi * self.frequencies_hz[0] * np.asarray(t, dtype=np.float64)
        a2 = 2.0 * np.pi * self.frequencies_hz[1] * np.asarray(t, dtype=np.float64)
        u = 0.5 * (np.cos(a1) + np.cos(a2))  # in the unit disc
        v = 0.5 * (np.sin(a1) - np.sin(a2))
        turn = 2.0 * np.pi * np.arange(self.lasers)[:, None] / self.lasers
        c, s = np.cos(turn), np.sin(turn)
        half_h, half_v = np.radians(self.field_deg[0]) / 2.0, np.radians(self.field_deg[1]) / 2.0
        return (s * u + c * v) * half_v, (c * u - s * v) * half_h


@dataclass(frozen=True)
class SensorModel:
    """One LiDAR: geometry, timing and the noise model.

    elevations_deg: one elevation per beam (any order; empty for a rosette). n_azimuth: columns
    per revolution (for a rosette: samples per laser per scan). rosette: the non-repetitive
    pattern, or None for a spinning sensor.
    range_noise_m: std of Gaussian range noise. angle_noise_deg: std of the per-ray pointing
    error (the beam is cast slightly off its nominal direction, the point reported along the
    nominal one, as a real sensor does). dropout: probability that a return is lost.
    intensity_noise: std of additive intensity noise (see `lidar` for the intensity model).
    full_range_albedo: surfaces this bright are seen out to max_range_m; darker ones only to
    max_range_m * sqrt(albedo / full_range_albedo) (returned power falls as 1 / range^2).
    The defaults are the values every preset shares unless it says otherwise.
    """

    name: str
    elevations_deg: tuple[float, ...]
    n_azimuth: int
    max_range_m: float
    min_range_m: float
    range_noise_m: float
    rate_hz: float = 10.0
    mount_height_m: float = 1.73
    angle_noise_deg: float = 0.01
    dropout: float = 0.02
    intensity_noise: float = 0.03
    full_range_albedo: float = 0.8
    rosette: Rosette | None = None

    def __post_init__(self) -> None:
        if self.rosette is None and len(self.elevations_deg) < 1:
            raise SimConfigError(f'sensor {self.name}: elevations_deg', 'needs at least one beam')
        if self.rosette is not None:
            if self.elevations_deg:
                raise SimConfigError(f'sensor {self.name}: elevations_deg', 'empty for a rosette')
            check_range(f'sensor {self.name}: rosette lasers', self.rosette.lasers, 1, 1000)
            for f in self.rosette.field_deg:
                check_range(f'sensor {self.name}: rosette field_deg', f, 1.0, 179.0)
            for f in self.rosette.frequencies_hz:
                check_range(f'sensor {self.name}: rosette frequencies_hz', f, 0.1, 10_000.0)
        for e in self.elevations_deg:
            check_range(f'sensor {self.name}: elevations_deg', e, -90.0, 90.0)
        check_range(f'sensor {self.name}: n_azimuth', self.n_azimuth, 8, 100_000)
        check_range(f'sensor {self.name}: min_range_m', self.min_range_m, 0.0, self.max_range_m)
        check_range(f'sensor {self.name}: max_range_m', self.max_range_m, 1.0, 10_000.0)
        check_range(f'sensor {self.name}: rate_hz', self.rate_hz, 0.1, 1000.0)
        check_range(f'sensor {self.name}: mount_height_m', self.mount_height_m, 0.1, 10.0)
        check_range(f'sensor {self.name}: range_noise_m', self.range_noise_m, 0.0, 1.0)
        check_range(f'sensor {self.name}: angle_noise_deg', self.angle_noise_deg, 0.0, 5.0)
        check_range(f'sensor {self.name}: dropout', self.dropout, 0.0, 1.0)
        check_range(f'sensor {self.name}: intensity_noise', self.intensity_noise, 0.0, 1.0)
        check_range(f'sensor {self.name}: full_range_albedo', self.full_range_albedo, 0.01, 1.0)

    @property
    def n_beams(self) -> int:
        """Number of beams (rings, or the lasers of a rosette)."""
        return len(self.elevations_deg) if self.rosette is None else self.rosette.lasers

    def noise_free(self) -> 'SensorModel':
        """Return this sensor without any noise or dropout (exact geometry)."""
        return replace(
            self, range_noise_m=0.0, angle_noise_deg=0.0, dropout=0.0, intensity_noise=0.0
        )

    def with_azimuth_steps(self, n_azimuth: int) -> 'SensorModel':
        """Return this sensor with another horizontal resolution (e.g. coarse, for tests)."""
        return replace(self, n_azimuth=n_azimuth)

    def column_times(self) -> np.ndarray:
        """Return the firing time (A,) s of each column after the scan's stamp."""
        return np.arange(self.n_azimuth, dtype=np.float64) / (self.n_azimuth * self.rate_hz)

    def ray_angles(self, start_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Elevation and azimuth (rad), each (B, A), rows by ring from ring 0.

        start_s: the scan's start time; only a rosette depends on it (its pattern runs on).
        """
        shape = (self.n_beams, self.n_azimuth)
        if self.rosette is not None:
            return self.rosette.angles(start_s + self.column_times())
        elevation = np.radians(np.sort(np.asarray(self.elevations_deg, dtype=np.float64)))
        azimuth = 2.0 * np.pi * np.arange(self.n_azimuth, dtype=np.float64) / self.n_azimuth
        return np.broadcast_to(elevation[:, None], shape), np.broadcast_to(azimuth, shape)


def directions(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """Return unit vectors (..., 3) for broadcastable elevation and azimuth arrays (rad)."""
    ce = np.cos(elevation)
    return np.stack(
        np.broadcast_arrays(ce * np.cos(azimuth), ce * np.sin(azimuth), np.sin(elevation)), -1
    )


# Velodyne HDL-64E S2 as KITTI records it: the upper block of 32 lasers spans +2.0 to -8.33 deg
# (~1/3 deg apart), the lower block -8.83 to -24.9 deg (~1/2 deg apart); 0.1728 deg azimuth step
# at 10 Hz; the sensor sits 1.73 m above the road; 120 m range at 80 % reflectivity.
_HDL64 = SensorModel(
    name='hdl64',
    elevations_deg=tuple(
        np.round(np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)], 4)
    ),
    n_azimuth=2083,
    max_range_m=120.0,
    min_range_m=2.5,
    range_noise_m=0.02,
)

# Ouster OS1-128: 128 beams uniformly over +-22.5 deg, 2048 columns at 10 Hz.
_OS1_128 = SensorModel(
    name='os1-128',
    elevations_deg=tuple(np.round(np.linspace(22.5, -22.5, 128), 4)),
    n_azimuth=2048,
    max_range_m=120.0,
    min_range_m=0.8,
    range_noise_m=0.03,
)

# Velodyne HDL-32E: 32 beams from +10.67 to -30.67 deg (1.33 deg apart), 0.16 deg at 10 Hz.
_HDL32 = SensorModel(
    name='hdl32',
    elevations_deg=tuple(np.round(np.linspace(10.67, -30.67, 32), 4)),
    n_azimuth=2250,
    max_range_m=100.0,
    min_range_m=1.0,
    range_noise_m=0.02,
)

# Velodyne VLP-16: 16 beams from -15 to +15 deg (2 deg apart), 0.2 deg azimuth step at 10 Hz,
# 100 m range, +-3 cm typical accuracy.
_VLP16 = SensorModel(
    name='vlp16',
    elevations_deg=tuple(float(e) for e in np.arange(-15.0, 16.0, 2.0)),
    n_azimuth=1800,
    max_range_m=100.0,
    min_range_m=0.5,
    range_noise_m=0.03,
)

# Ouster OS0-128 (Rev 6 class): 128 beams uniformly over +-45 deg (90 deg field), the default
# 1024 x 10 Hz mode, ~50 m at 80 % reflectivity, 0.3 m minimum range, ~3 cm precision.
_OS0_128 = SensorModel(
    name='os0-128',
    elevations_deg=tuple(np.round(np.linspace(45.0, -45.0, 128), 4)),
    n_azimuth=1024,
    max_range_m=50.0,
    min_range_m=0.3,
    range_noise_m=0.03,
)

# Ouster OS1-64 (Rev 6 class): 64 beams uniformly over +-22.5 deg, 1024 x 10 Hz, 120 m at 80 %.
_OS1_64 = SensorModel(
    name='os1-64',
    elevations_deg=tuple(np.round(np.linspace(22.5, -22.5, 64), 4)),
    n_azimuth=1024,
    max_range_m=120.0,
    min_range_m=0.8,
    range_noise_m=0.03,
)

# Hesai PandarXT-32 (the real handheld sequence's sensor): 32 beams from -16 to +15 deg (1 deg
# apart), 0.18 deg at 10 Hz, 0.05-120 m, +-1 cm accuracy.
_XT32 = SensorModel(
    name='xt32',
    elevations_deg=tuple(float(e) for e in np.arange(-16.0, 16.0, 1.0)),
    n_azimuth=2000,
    max_range_m=120.0,
    min_range_m=0.05,
    range_noise_m=0.01,
)

# Livox Avia, non-repetitive mode: 70.4 x 77.2 deg field, 240 000 points/s (6 lasers x 4000
# samples per 10 Hz scan), 450 m at 80 % reflectivity, 1 m minimum, 2 cm range precision,
# < 0.05 deg angular precision. The prism rates are ours (Livox does not publish them): they
# give a rosette that covers most of the field within 0.1 s and never repeats.
_LIVOX = SensorModel(
    name='livox',
    elevations_deg=(),
    n_azimuth=4000,
    max_range_m=450.0,
    min_range_m=1.0,
    range_noise_m=0.02,
    angle_noise_deg=0.05,
    rosette=Rosette(field_deg=(70.4, 77.2), frequencies_hz=(131.7, 84.3 * np.sqrt(2)), lasers=6),
)

_PRESETS = {
    s.name: s for s in (_HDL64, _OS1_128, _HDL32, _VLP16, _OS0_128, _OS1_64, _XT32, _LIVOX)
}
assert tuple(_PRESETS) == SENSOR_NAMES


def sensor_model(name: str) -> SensorModel:
    """Return the preset sensor called `name` (one of SENSOR_NAMES)."""
    check_choice('sensor', name, SENSOR_NAMES)
    return _PRESETS[name]
