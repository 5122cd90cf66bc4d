"""Sensor rigs: what carries the LiDAR (a car, a person's hand, a legged robot) and how it moves.

A rig sets the sensor's height above the ground, its speed, a smooth tilting motion on top of
the terrain-following pose, and the body that hides part of the field from the sensor.

Motion: roll, pitch and yaw offsets (deg) and heave (m) are each a bias plus a sum of sines,
bias + sum_k a_k sin(2 pi f_k t + phase_k). Each rig has a gait frequency (steps per second,
drawn per sequence); every wave's frequency is a fixed multiple of it: multiples of 0.5, 1 and
2 are the gait's sway and bounce (a walker's roll sways once per stride, its pitch and height
bob once per step), small irrational-looking multiples (0.061, ...) the slow wander of a hand.
Biases and phases are drawn per sequence; the amplitudes are the rig's, so by construction
|roll| and |pitch| never exceed `RigModel.max_tilt_deg` (<= 20 deg). The car rig has no motion
of its own and no body: it is the simulator as before (the vehicle follows the terrain).

Bodies are boxes in the sensor frame (the operator behind a handheld device, the robot's body
and legs under its sensor): they move with the sensor. See `LidarSimulator` for what they do.
"""

from dataclasses import dataclass

import numpy as np

from skd_ros.sim.config import RIG_NAMES, SimConfigError, check_choice, check_range

MAX_TILT_DEG = 20.0
_CHANNELS = ('roll', 'pitch', 'yaw', 'heave')


@dataclass(frozen=True)
class RigModel:
    """One rig.

    height_m: sensor height above the ground (None: the sensor preset's mount height).
    speed_ms: (min, max) cruise speed (None: the world's vehicle speeds). gait_hz: (min, max)
    step frequency. bias_deg: (roll, pitch) biases are uniform within +-these. waves: rows
    (channel, amplitude, multiple of the gait frequency); channel in roll, pitch, yaw (deg) or
    heave (m). body: occluding boxes (x0, y0, z0, x1, y1, z1) in the sensor frame.
    """

    name: str
    height_m: float | None
    speed_ms: tuple[float, float] | None
    gait_hz: tuple[float, float]
    bias_deg: tuple[float, float]
    waves: tuple[tuple[str, float, float], ...]
    body: tuple[tuple[float, float, float, float, float, float], ...]

    def __post_init__(self) -> None:
        for channel, amplitude, multiple in self.waves:
            check_choice(f'rig {self.name}: wave channel', channel, _CHANNELS)
            check_range(f'rig {self.name}: wave amplitude', amplitude, 0.0, 90.0)
            check_range(f'rig {self.name}: wave multiple', multiple, 0.0, 10.0)
        for axis in ('roll', 'pitch'):
            check_range(f'rig {self.name}: max {axis}', self.max_tilt_deg(axis), 0, MAX_TILT_DEG)
        for box in self.body:
            if not all(lo < hi for lo, hi in zip(box[:3], box[3:], strict=True)):
                raise SimConfigError(f'rig {self.name}: body', f'box {box} has min >= max')

    def sensor_height_m(self, preset_height_m: float) -> float:
        """Return the sensor's height above the ground: the rig's, or the sensor preset's (car)."""
        return preset_height_m if self.height_m is None else self.height_m

    def max_tilt_deg(self, axis: str) -> float:
        """Largest |roll| or |pitch| (deg) the motion can reach: bias bound + amplitudes."""
        bias = self.bias_deg[('roll', 'pitch').index(axis)]
        return bias + sum(a for c, a, _ in self.waves if c == axis)

    def motion(self, rng: np.random.Generator) -> 'RigMotion | None':
        """Draw one sequence's motion (gait frequency, biases, phases); None for a still rig."""
        if not self.waves and not any(self.bias_deg):
            return None
        gait = rng.uniform(*self.gait_hz)
        bias = np.zeros(len(_CHANNELS))
        bias[:2] = rng.uniform(-1.0, 1.0, 2) * np.asarray(self.bias_deg)
        channel = np.array([_CHANNELS.index(c) for c, _, _ in self.waves])
        amplitude = np.array([a for _, a, _ in self.waves])
        frequency = gait * np.array([m for _, _, m in self.waves])
        phase = rng.uniform(0.0, 2.0 * np.pi, len(self.waves))
        mixing = np.zeros((len(self.waves), len(_CHANNELS)))
        mixing[np.arange(len(self.waves)), channel] = amplitude
        return RigMotion(bias=bias, frequency=frequency, phase=phase, mixing=mixing)


@dataclass(frozen=True)
class RigMotion:
    """One drawn motion: offsets(t) = bias + sin(2 pi frequency t + phase) @ mixing."""

    bias: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray
    mixing: np.ndarray

    def offsets(self, t: np.ndarray) -> np.ndarray:
        """(..., 4): roll, pitch, yaw (deg) and heave (m) at times `t` (s)."""
        t = np.asarray(t, dtype=np.float64)[..., None]
        return self.bias + np.sin(2.0 * np.pi * self.frequency * t + self.phase) @ self.mixing

    def transform(self, t: np.ndarray) -> np.ndarray:
        """(..., 4, 4) offset of the sensor from its terrain-following pose at times `t`.

        Rotation Rz(yaw) Ry(pitch) Rx(roll) about the sensor; `heave` along the up axis of the
        terrain-following frame.
        """
        roll, pitch, yaw, heave = np.moveaxis(self.offsets(t), -1, 0)
        r, p, y = np.radians(roll), np.radians(pitch), np.radians(yaw)
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
        out = np.zeros(np.shape(roll) + (4, 4))
        out[..., 0, :3] = np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
        out[..., 1, :3] = np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
        out[..., 2, :3] = np.stack([-sp, cp * sr, cp * cr], -1)
        out[..., 2, 3] = heave
        out[..., 3, 3] = 1.0
        return out


# A car: the sensor on the roof, following the road (no motion of its own, so its gait is
# never used, and no body).
_CAR = RigModel(
    name='car', height_m=None, speed_ms=None, gait_hz=(1.0, 1.0), bias_deg=(0.0, 0.0), waves=(),
    body=(),
)  # fmt: skip

# A person walking with the sensor held up in front of the face (1.5 m): the hand wanders
# slowly in roll, pitch and yaw, the stride sways and bobs the device; the operator's head,
# torso, arms and legs stand behind and below it.
_HANDHELD = RigModel(
    name='handheld',
    height_m=1.5,
    speed_ms=(1.0, 1.5),
    gait_hz=(1.6, 2.0),
    bias_deg=(5.0, 8.0),
    waves=(
        ('roll', 5.0, 0.061), ('roll', 4.0, 0.137), ('roll', 2.0, 0.5),
        ('pitch', 5.0, 0.083), ('pitch', 4.0, 0.151), ('pitch', 1.5, 1.0),
        ('yaw', 10.0, 0.047), ('yaw', 5.0, 0.109), ('yaw', 1.5, 0.5),
        ('heave', 0.05, 0.071), ('heave', 0.02, 1.0),
    ),
    body=(
        (-0.52, -0.10, -0.12, -0.30, 0.10, 0.15),  # head
        (-0.55, -0.23, -0.85, -0.28, 0.23, -0.12),  # torso
        (-0.30, -0.20, -0.35, -0.04, 0.20, -0.20),  # forearms and hands under the device
        (-0.50, -0.20, -1.55, -0.30, 0.20, -0.85),  # legs
    ),
)  # fmt: skip

# A quadruped (ANYmal / Spot class) trotting with the sensor on a short mast 0.2 m above its
# back (0.65 m above the ground): the trot rolls the body once per stride and bounces it
# twice; the body hides the field below about -30 deg ahead and -42 deg to the sides.
_LEGGED = RigModel(
    name='legged',
    height_m=0.65,
    speed_ms=(0.5, 1.0),
    gait_hz=(1.5, 2.5),
    bias_deg=(1.0, 2.0),
    waves=(
        ('roll', 2.5, 1.0), ('roll', 1.0, 0.113),
        ('pitch', 1.5, 2.0), ('pitch', 1.0, 0.089),
        ('yaw', 1.5, 1.0),
        ('heave', 0.015, 2.0),
    ),
    body=(
        (-0.55, -0.22, -0.42, 0.35, 0.22, -0.20),  # body
        (0.21, 0.17, -0.66, 0.29, 0.25, -0.42),  # legs
        (0.21, -0.25, -0.66, 0.29, -0.17, -0.42),
        (-0.49, 0.17, -0.66, -0.41, 0.25, -0.42),
        (-0.49, -0.25, -0.66, -0.41, -0.17, -0.42),
    ),
)  # fmt: skip

_PRESETS = {r.name: r for r in (_CAR, _HANDHELD, _LEGGED)}
assert tuple(_PRESETS) == RIG_NAMES


def rig_model(name: str) -> RigModel:
    """Return the preset rig called `name` (one of RIG_NAMES)."""
    check_choice('rig', name, RIG_NAMES)
    return _PRESETS[name]
