"""Spinning-LiDAR models: beam layout, range, rate, mounting and the noise they add.

Angles follow the sensor frame (x forward, y left, z up): azimuth 0 looks forward and grows
counter-clockwise (towards +y); elevation is positive upwards. A revolution starts at azimuth 0
and sweeps counter-clockwise, as KITTI's scans are cut facing forward; column j fires at
time j / (n_azimuth * rate_hz) after the scan's stamp. Rings are numbered from the lowest beam
(ring 0) up, as the Velodyne ROS driver does.
"""

from dataclasses import dataclass, replace

import numpy as np

from skd_ros.sim.config import SENSOR_NAMES, SimConfigError, check_choice, check_range


@dataclass(frozen=True)
class SensorModel:
    """One LiDAR: geometry, timing and the noise model.

    elevations_deg: one elevation per beam (any order). n_azimuth: columns per revolution.
    range_noise_m: std of Gaussian range noise. angle_noise_deg: std of the per-ray pointing
    error (the beam is cast slightly off its nominal direction, the point reported along the
    nominal one, as a real sensor does). dropout: probability that a return is lost.
    intensity_noise: std of additive intensity noise (see `lidar` for the intensity model).
    full_range_albedo: surfaces this bright are seen out to max_range_m; darker ones only to
    max_range_m * sqrt(albedo / full_range_albedo) (returned power falls as 1 / range^2).
    """

    name: str
    elevations_deg: tuple[float, ...]
    n_azimuth: int
    max_range_m: float
    min_range_m: float
    rate_hz: float
    mount_height_m: float
    range_noise_m: float
    angle_noise_deg: float
    dropout: float
    intensity_noise: float
    full_range_albedo: float

    def __post_init__(self) -> None:
        if len(self.elevations_deg) < 1:
            raise SimConfigError(f'sensor {self.name}: elevations_deg', 'needs at least one beam')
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
        """Number of beams (rings)."""
        return len(self.elevations_deg)

    def noise_free(self) -> 'SensorModel':
        """Return this sensor without any noise or dropout (exact geometry)."""
        return replace(
            self, range_noise_m=0.0, angle_noise_deg=0.0, dropout=0.0, intensity_noise=0.0
        )

    def with_azimuth_steps(self, n_azimuth: int) -> 'SensorModel':
        """Return this sensor with another horizontal resolution (e.g. coarse, for tests)."""
        return replace(self, n_azimuth=n_azimuth)

    def ray_grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the beam layout: elevation (B,) rad by ring, azimuth (A,) rad, time (A,) s."""
        elevation = np.radians(np.sort(np.asarray(self.elevations_deg, dtype=np.float64)))
        column = np.arange(self.n_azimuth, dtype=np.float64)
        azimuth = 2.0 * np.pi * column / self.n_azimuth
        time = column / (self.n_azimuth * self.rate_hz)
        return elevation, azimuth, time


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
    rate_hz=10.0,
    mount_height_m=1.73,
    range_noise_m=0.02,
    angle_noise_deg=0.01,
    dropout=0.02,
    intensity_noise=0.03,
    full_range_albedo=0.8,
)

# Ouster OS1-128: 128 beams uniformly over +-22.5 deg, 2048 columns at 10 Hz.
_OS1_128 = SensorModel(
    name='os1-128',
    elevations_deg=tuple(np.round(np.linspace(22.5, -22.5, 128), 4)),
    n_azimuth=2048,
    max_range_m=120.0,
    min_range_m=0.8,
    rate_hz=10.0,
    mount_height_m=1.73,
    range_noise_m=0.03,
    angle_noise_deg=0.01,
    dropout=0.02,
    intensity_noise=0.03,
    full_range_albedo=0.8,
)

# Velodyne HDL-32E: 32 beams from +10.67 to -30.67 deg (1.33 deg apart), 0.16 deg at 10 Hz.
_HDL32 = SensorModel(
    name='hdl32',
    elevations_deg=tuple(np.round(np.linspace(10.67, -30.67, 32), 4)),
    n_azimuth=2250,
    max_range_m=100.0,
    min_range_m=1.0,
    rate_hz=10.0,
    mount_height_m=1.73,
    range_noise_m=0.02,
    angle_noise_deg=0.01,
    dropout=0.02,
    intensity_noise=0.03,
    full_range_albedo=0.8,
)

_PRESETS = {s.name: s for s in (_HDL64, _OS1_128, _HDL32)}
assert tuple(_PRESETS) == SENSOR_NAMES


def sensor_model(name: str) -> SensorModel:
    """Return the preset sensor called `name` (one of SENSOR_NAMES)."""
    check_choice('sensor', name, SENSOR_NAMES)
    return _PRESETS[name]
