"""Synthetic LiDAR worlds and scans with exact poses (issue #3).

Procedural worlds (`make_world`), spinning-LiDAR models (`sensor_model`: 'hdl64', 'os1-128',
'hdl32'), drives on the road grid (`Sequence`, `make_trajectory`), ray casting with Open3D
(`LidarSimulator`), outputs as KITTI folders or rosbag2 (`write_kitti`, `write_bag`; the CLI is
`skd_simulate`), and streamed training pairs (`PairSampler`, see `skd_ros.sim.pairs`).
"""

from skd_ros.sim.config import SamplerConfig, SequenceConfig, SimConfigError, WorldConfig
from skd_ros.sim.lidar import POINT_DTYPE, LidarSimulator, SimulatedScan
from skd_ros.sim.mesh import GROUND_LABELS, Label, Mesh
from skd_ros.sim.output import OutputExistsError, prepare_output, write_bag, write_kitti
from skd_ros.sim.pairs import PairSampler, ScanPair
from skd_ros.sim.sensor import SensorModel, sensor_model
from skd_ros.sim.sequence import Frame, Sequence
from skd_ros.sim.trajectory import Trajectory, make_trajectory, pose_on_ground
from skd_ros.sim.world import World, make_world

__all__ = [
    'GROUND_LABELS',
    'POINT_DTYPE',
    'Frame',
    'Label',
    'LidarSimulator',
    'Mesh',
    'OutputExistsError',
    'PairSampler',
    'SamplerConfig',
    'ScanPair',
    'SensorModel',
    'Sequence',
    'SequenceConfig',
    'SimConfigError',
    'SimulatedScan',
    'Trajectory',
    'World',
    'WorldConfig',
    'make_trajectory',
    'make_world',
    'pose_on_ground',
    'prepare_output',
    'sensor_model',
    'write_bag',
    'write_kitti',
]
