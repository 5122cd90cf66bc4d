"""A simulated drive (or walk): scans at the sensor rate along a random route, exact poses.

Poses are T_world_sensor with the world frame equal to the first scan's sensor frame (as KITTI
poses start at the identity), or the generated world's own frame (`pose_frame='world'`, shared
by every drive of one world); `Frame.pose` is exactly the pose every ray of that scan (or,
with motion distortion, its first column) was cast from. Scan k is stamped k / rate seconds after
the start; all randomness of scan k comes from the generator seeded by (seed, k), so scans do
not depend on each other. The rig (`skd_ros.sim.rig`) sets the sensor's height, speed, own
motion (drawn from the generator seeded by (seed, 0x71C)) and occluding body.
"""

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from skd_ros.sim.config import SequenceConfig, WorldConfig
from skd_ros.sim.lidar import LidarSimulator, SimulatedScan
from skd_ros.sim.rig import RigModel, rig_model
from skd_ros.sim.sensor import SensorModel, sensor_model
from skd_ros.sim.trajectory import Trajectory, make_trajectory
from skd_ros.sim.world import World, make_world


@dataclass(frozen=True)
class Frame:
    """One scan of a sequence: index, time (s since the first scan), pose (4x4), the scan."""

    index: int
    time_s: float
    pose: np.ndarray
    scan: SimulatedScan


class Sequence:
    """World, sensor, rig and trajectory of a `SequenceConfig`; iterate to simulate frames."""

    def __init__(self, config: SequenceConfig) -> None:
        self.config = config
        sensor = sensor_model(config.sensor)
        if config.azimuth_steps is not None:
            sensor = sensor.with_azimuth_steps(config.azimuth_steps)
        self.sensor: SensorModel = sensor if config.noise else sensor.noise_free()
        self.rig: RigModel = rig_model(config.rig)
        world_seed = config.seed if config.world_seed is None else config.world_seed
        self.world: World = make_world(WorldConfig(config.world, world_seed))
        period = 1.0 / (config.rate_hz or self.sensor.rate_hz)
        self.trajectory: Trajectory = make_trajectory(
            self.world, np.random.default_rng([config.seed, 0x7A]), (config.n_scans + 1) * period,
            self.rig.sensor_height_m(self.sensor.mount_height_m), self.rig.speed_ms,
            self.rig.motion(np.random.default_rng([config.seed, 0x71C])), laps=config.laps,
        )  # fmt: skip
        self.times = np.arange(config.n_scans) * period
        world_poses = self.trajectory.pose_at(self.times)
        if config.pose_frame == 'world':
            self.poses = world_poses
        else:
            self.poses = np.linalg.inv(world_poses[0]) @ world_poses  # (N, 4, 4)
            self.poses[0] = np.eye(4)  # exactly, not up to rounding
        self.simulator = LidarSimulator(self.world.mesh, self.sensor, np.array(self.rig.body))

    def __len__(self) -> int:
        return self.config.n_scans

    def frame(self, index: int) -> Frame:
        """Simulate scan `index` (0 <= index < len)."""
        if not 0 <= index < len(self):
            raise IndexError(f'scan index {index} out of range (0..{len(self) - 1})')
        t = self.times[index]
        pose = self.trajectory.pose_at(t)
        pose_end = None
        if self.config.motion_distortion:
            pose_end = self.trajectory.pose_at(t + 1.0 / self.sensor.rate_hz)
        rng = np.random.default_rng([self.config.seed, index])
        scan = self.simulator.scan(pose, rng, pose_end, start_s=float(t))
        return Frame(index, float(t), self.poses[index], scan)

    def __iter__(self) -> Iterator[Frame]:
        for index in range(len(self)):
            yield self.frame(index)
