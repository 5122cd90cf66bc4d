"""Trajectories on a world's road grid (or corridors, aisles, trails), and sensor poses.

A route starts with a loop around one block (so a drive of a few hundred metres revisits its
start; `laps` loops for more), then walks the inner road grid at random without U-turns, which
brings more revisits.
The route is a polyline on the right-hand lane with circular-arc corners; the speed follows the
cruise speed on straights and is limited on arcs by lateral acceleration, with bounded
acceleration and braking. Poses put the sensor `mount_height` above the terrain along its
normal, so the vehicle pitches and rolls with the ground; a rig's own motion
(`skd_ros.sim.rig.RigMotion`) tilts and lifts the sensor on top of that.
"""

from dataclasses import dataclass

import numpy as np

from skd_ros.sim.rig import RigMotion
from skd_ros.sim.world import World

_STEP_M = 0.25  # arc-length sampling of the path
_LATERAL_ACCEL = 2.0  # m/s^2 in turns
_ACCEL, _BRAKE = 1.2, 2.0  # m/s^2


def pose_on_ground(world: World, x, y, heading, mount_height: float) -> np.ndarray:
    """T_world_sensor (..., 4, 4) of a sensor at xy heading `heading`, on the terrain."""
    x, y, heading = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (x, y, heading))
    )
    gx, gy = world.terrain_gradient(x, y)
    up = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    up /= np.linalg.norm(up, axis=-1, keepdims=True)
    fwd = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], -1)
    fwd -= (fwd * up).sum(-1, keepdims=True) * up
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    left = np.cross(up, fwd)
    pose = np.zeros(x.shape + (4, 4))
    pose[..., :3, 0], pose[..., :3, 1], pose[..., :3, 2] = fwd, left, up
    ground = np.stack([x, y, world.terrain_height(x, y)], -1)
    pose[..., :3, 3] = ground + mount_height * up
    pose[..., 3, 3] = 1.0
    return pose


@dataclass(frozen=True)
class Trajectory:
    """A drive sampled every `_STEP_M` metres of path: time, position, heading, speed.

    motion: the rig's own motion (None: the sensor follows the terrain rigidly).
    """

    world: World
    mount_height: float
    t: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    motion: RigMotion | None = None

    @property
    def duration(self) -> float:
        """Seconds from start to end of the path."""
        return float(self.t[-1])

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """T_world_sensor (..., 4, 4) at times `t` (s); must lie within [0, duration]."""
        t = np.asarray(t, dtype=np.float64)
        if np.any(t < 0.0) or np.any(t > self.duration):
            raise ValueError(f'time outside the trajectory [0, {self.duration:.1f}] s')
        x = np.interp(t, self.t, self.xy[:, 0])
        y = np.interp(t, self.t, self.xy[:, 1])
        heading = np.interp(t, self.t, self.heading)
        pose = pose_on_ground(self.world, x, y, heading, self.mount_height)
        return pose if self.motion is None else pose @ self.motion.transform(t)


def make_trajectory(
    world: World,
    rng: np.random.Generator,
    duration_s: float,
    mount_height: float,
    speed_ms: tuple[float, float] | None = None,
    motion: RigMotion | None = None,
    laps: int = 0,
) -> Trajectory:
    """Return a random drive on `world`'s inner road grid lasting at least `duration_s` s.

    speed_ms: (min, max) cruise speed (None: the world's vehicle speeds). motion: the rig's.
    laps: times round the first block before the random walk (0 and 1: once).
    """
    lo, hi = world.cruise_speed_ms if speed_ms is None else speed_ms
    nodes = _route(world, rng, min_length=duration_s * hi + 100.0, laps=max(laps, 1))
    xy, heading, curvature, segment = _path(world, nodes, rng)
    start = int(rng.uniform(0.3, 0.7) * np.count_nonzero(segment == 0))  # start mid-block
    xy, heading, curvature, segment = (
        xy[start:],
        heading[start:],
        curvature[start:],
        segment[start:],
    )
    cruise = rng.uniform(lo, hi, segment.max() + 1)[segment]
    limit = np.minimum(cruise, np.sqrt(_LATERAL_ACCEL / np.maximum(np.abs(curvature), 1e-9)))
    speed = limit.copy()
    for i in range(1, len(speed)):  # acceleration limit (a scan over path samples, not points)
        speed[i] = min(speed[i], np.sqrt(speed[i - 1] ** 2 + 2 * _ACCEL * _STEP_M))
    for i in range(len(speed) - 2, -1, -1):
        speed[i] = min(speed[i], np.sqrt(speed[i + 1] ** 2 + 2 * _BRAKE * _STEP_M))
    t = np.concatenate([[0.0], np.cumsum(2.0 * _STEP_M / (speed[1:] + speed[:-1]))])
    return Trajectory(world, mount_height, t, xy, heading, speed, motion)


def _route(
    world: World, rng: np.random.Generator, min_length: float, laps: int = 1
) -> list[tuple[int, int]]:
    """Grid nodes (i, j) on the inner roads: `laps` loops around one block, then a random walk."""
    nx, ny = len(world.road_x), len(world.road_y)
    inner = {(i, j) for i in range(1, nx - 1) for j in range(1, ny - 1)}
    i, j = int(rng.integers(1, nx - 2)), int(rng.integers(1, ny - 2))
    loop = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1), (i, j)]
    if rng.random() < 0.5:
        loop = loop[::-1]
    nodes = list(loop) + list(loop[1:]) * (laps - 1)

    def length(a, b):
        return abs(world.road_x[a[0]] - world.road_x[b[0]]) + abs(
            world.road_y[a[1]] - world.road_y[b[1]]
        )

    total = sum(length(a, b) for a, b in zip(nodes[:-1], nodes[1:], strict=True))
    while total < min_length:
        (pi, pj), (ci, cj) = nodes[-2], nodes[-1]
        straight = (ci - pi, cj - pj)
        options = [
            d
            for d in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if d != (-straight[0], -straight[1]) and (ci + d[0], cj + d[1]) in inner
        ]
        weights = np.array([2.0 if d == straight else 1.0 for d in options])
        d = options[rng.choice(len(options), p=weights / weights.sum())]
        nodes.append((ci + d[0], cj + d[1]))
        total += length(nodes[-2], nodes[-1])
    return nodes


def _path(world: World, nodes, rng):
    """Dense samples (xy, heading, curvature, straight-segment index) of the lane path."""
    points = np.array([[world.road_x[i], world.road_y[j]] for i, j in nodes])
    dirs = np.diff(points, axis=0)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    right = np.stack([dirs[:, 1], -dirs[:, 0]], 1) * world.lane_offset_m
    # Lane-line corners: the node shifted right of both the incoming and outgoing direction.
    corners = [points[0] + right[0]]
    turns = []
    for k in range(1, len(points) - 1):
        if np.allclose(dirs[k - 1], dirs[k]):
            continue
        corners.append(points[k] + right[k - 1] + right[k])
        a, b = dirs[k - 1], dirs[k]
        turns.append(float(a[0] * b[1] - a[1] * b[0]))  # +1 left, -1 right
    corners.append(points[-1] + right[-1])
    corners = np.array(corners)
    xy, heading, curvature, segment = [], [], [], []
    start = corners[0]
    for k in range(1, len(corners)):
        e = (corners[k] - corners[k - 1]) / np.linalg.norm(corners[k] - corners[k - 1])
        end = corners[k]
        radius = 0.0
        if k < len(corners) - 1:
            left, right = world.turn_radius_m
            radius = rng.uniform(*left) if turns[k - 1] > 0 else rng.uniform(*right)
            end = corners[k] - e * radius
        n = max(1, int(np.linalg.norm(end - start) / _STEP_M))
        f = np.arange(n)[:, None] / n
        xy.append(start + f * (end - start))
        heading.append(np.full(n, np.arctan2(e[1], e[0])))
        curvature.append(np.zeros(n))
        segment.append(np.full(n, k - 1))
        if radius == 0.0:
            xy.append(end[None])
            heading.append(heading[-1][:1])
            curvature.append(np.zeros(1))
            segment.append(np.full(1, k - 1))
            break
        sign = turns[k - 1]
        left = np.array([-e[1], e[0]])
        center = end + sign * radius * left
        n_arc = max(2, int(radius * np.pi / 2 / _STEP_M))
        phi = np.arange(n_arc) / n_arc * (np.pi / 2) * sign
        h0 = np.arctan2(e[1], e[0])
        rel = end - center
        c, s = np.cos(phi), np.sin(phi)
        xy.append(center + np.stack([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]], 1))
        heading.append(h0 + phi)
        curvature.append(np.full(n_arc, sign / radius))
        segment.append(np.full(n_arc, k - 1))
        e2 = (corners[k + 1] - corners[k]) / np.linalg.norm(corners[k + 1] - corners[k])
        start = corners[k] + e2 * radius
    heading = np.unwrap(np.concatenate(heading))
    return np.concatenate(xy), heading, np.concatenate(curvature), np.concatenate(segment)
