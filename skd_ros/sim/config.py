"""Configuration of the simulator: the error type and the validated config dataclasses.

Every config checks its fields in `__post_init__` and raises `SimConfigError` naming the field.
"""

from dataclasses import dataclass


class SimConfigError(ValueError):
    """A simulator setting is invalid; the message names the field and the problem."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f'{field}: {problem}')


def check_choice(field: str, value: str, choices) -> None:
    """Raise `SimConfigError` unless `value` is one of `choices`."""
    if value not in choices:
        raise SimConfigError(field, f'unknown value {value!r}; choose one of {sorted(choices)}')


def check_range(field: str, value: float, low: float, high: float = float('inf')) -> None:
    """Raise `SimConfigError` unless low <= value <= high."""
    if not low <= value <= high:
        raise SimConfigError(field, f'{value} is outside [{low}, {high}]')


WORLD_STYLES = ('urban', 'suburban', 'sparse')  # the street worlds (road grids for cars)
SCENE_STYLES = ('indoor', 'construction', 'forest')  # walkable scenes beyond streets
WORLD_NAMES = WORLD_STYLES + SCENE_STYLES
SENSOR_NAMES = ('hdl64', 'os1-128', 'hdl32', 'vlp16', 'os0-128', 'os1-64', 'xt32', 'livox')
RIG_NAMES = ('car', 'handheld', 'legged')
POSE_FRAMES = ('first', 'world')


@dataclass(frozen=True)
class WorldConfig:
    """Which procedural world: `style` in WORLD_NAMES, generated from `seed`."""

    style: str = 'urban'
    seed: int = 0

    def __post_init__(self) -> None:
        check_choice('world', self.style, WORLD_NAMES)
        check_range('world seed', self.seed, 0, 2**63 - 1)


@dataclass(frozen=True)
class SequenceConfig:
    """A simulated drive: `n_scans` scans at the sensor rate along a random route.

    seed: world, route and noise all derive from it. sensor/world/rig: preset names (the rig
    sets the sensor's height, speed, tilting motion and body occlusion; see `skd_ros.sim.rig`).
    noise: range/angle noise, dropouts and intensity noise on (False gives exact geometry).
    motion_distortion: each azimuth column is cast from the pose at its own firing time.
    azimuth_steps: override the sensor's azimuth resolution (columns per revolution), e.g. for
    fast tests; None keeps the preset.
    world_seed: the world's seed (None: `seed`), so two drives can share a world. laps: drive
    round the first block this many times before the random walk (0: once; more: loops to
    close). rate_hz: scans per second (None: the sensor's rate; less keeps fewer scans per
    metre). pose_frame: 'first' (poses relative to the first scan, as KITTI) or 'world' (the
    world's frame, which every drive of one world shares).
    """

    seed: int = 0
    n_scans: int = 100
    sensor: str = 'hdl64'
    world: str = 'urban'
    rig: str = 'car'
    noise: bool = True
    motion_distortion: bool = False
    azimuth_steps: int | None = None
    world_seed: int | None = None
    laps: int = 0
    rate_hz: float | None = None
    pose_frame: str = 'first'

    def __post_init__(self) -> None:
        check_range('seed', self.seed, 0, 2**63 - 1)
        check_range('n_scans', self.n_scans, 1, 1_000_000)
        check_choice('sensor', self.sensor, SENSOR_NAMES)
        check_choice('world', self.world, WORLD_NAMES)
        check_choice('rig', self.rig, RIG_NAMES)
        if self.azimuth_steps is not None:
            check_range('azimuth_steps', self.azimuth_steps, 8, 100_000)
        if self.world_seed is not None:
            check_range('world_seed', self.world_seed, 0, 2**63 - 1)
        check_range('laps', self.laps, 0, 100)
        if self.rate_hz is not None:
            check_range('rate_hz', self.rate_hz, 0.1, 100.0)
        check_choice('pose_frame', self.pose_frame, POSE_FRAMES)


@dataclass(frozen=True)
class SamplerConfig:
    """Training pairs from simulated scans (see `skd_ros.sim.pairs`).

    seed: everything derives from it; pair i is the same whatever the iteration order.
    sensor/world/rig: preset names (a rig other than 'car' tilts each scan as the rig would at a
    random moment of its motion; see `skd_ros.sim.rig`). n_worlds: worlds (seeds derived from
    `seed`) that pairs are drawn from, each cached after first use.
    positive_min_m/positive_max_m: distance range of the target's sensor origin from the
    source's. negative_min_m: minimum distance of the negative scan (None: no negative; the
    indoor and construction worlds are 50-110 m across: there use at most ~30 m).
    yaw_jitter_deg: the target's heading differs from the source's road heading by up to this
    much (uniform). max_points: random subsample of each cloud to at most this many points
    (None keeps all). num_pairs: length of the stream (None: endless). noise/azimuth_steps: as
    in `SequenceConfig`.
    """

    seed: int = 0
    sensor: str = 'hdl64'
    world: str = 'urban'
    rig: str = 'car'
    n_worlds: int = 4
    positive_min_m: float = 0.0
    positive_max_m: float = 5.0
    negative_min_m: float | None = 50.0
    yaw_jitter_deg: float = 10.0
    max_points: int | None = None
    num_pairs: int | None = None
    noise: bool = True
    azimuth_steps: int | None = None

    def __post_init__(self) -> None:
        check_range('seed', self.seed, 0, 2**63 - 1)
        check_choice('sensor', self.sensor, SENSOR_NAMES)
        check_choice('world', self.world, WORLD_NAMES)
        check_choice('rig', self.rig, RIG_NAMES)
        check_range('n_worlds', self.n_worlds, 1, 10_000)
        check_range('positive_min_m', self.positive_min_m, 0.0, 50.0)
        check_range('positive_max_m', self.positive_max_m, max(self.positive_min_m, 0.1), 50.0)
        if self.negative_min_m is not None:
            check_range('negative_min_m', self.negative_min_m, self.positive_max_m, 200.0)
        check_range('yaw_jitter_deg', self.yaw_jitter_deg, 0.0, 180.0)
        if self.max_points is not None:
            check_range('max_points', self.max_points, 1, 10_000_000)
        if self.num_pairs is not None:
            check_range('num_pairs', self.num_pairs, 1, 2**62)
        if self.azimuth_steps is not None:
            check_range('azimuth_steps', self.azimuth_steps, 8, 100_000)
