"""Synthetic LiDAR worlds and scans with exact poses.

Procedural worlds (`make_world`: streets 'urban', 'suburban', 'sparse' and scenes 'indoor',
'construction', 'forest'), LiDAR models (`sensor_model`: spinning 'hdl64', 'os1-128', 'hdl32',
'vlp16', 'os0-128', 'os1-64', 'xt32' and the non-repetitive 'livox' rosette), rigs that carry
them (`rig_model`: 'car', 'handheld', 'legged': height, speed, tilting motion, body
occlusion), drives and walks on the world's grid (`Sequence`, `make_trajectory`), ray casting
with Open3D (`LidarSimulator`), outputs as KITTI folders or rosbag2 (`write_kitti`,
`write_bag`; the CLI is `skd_simulate`), and streamed training pairs (`PairSampler`, see
`skd_ros.sim.pairs`).
"""

from skd_ros.sim.config import SamplerConfig, SequenceConfig, SimConfigError, WorldConfig
from skd_ros.sim.lidar import POINT_DTYPE, LidarSimulator, SimulatedScan
from skd_ros.sim.mesh import GROUND_LABELS, Label, Mesh
from skd_ros.sim.output import OutputExistsError, prepare_output, write_bag, write_kitti
from skd_ros.sim.pairs import PairSampler, ScanPair
from skd_ros.sim.rig import RigModel, RigMotion, rig_model
from skd_ros.sim.sensor import Rosette, SensorModel, sensor_model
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
    'RigModel',
    'RigMotion',
    'Rosette',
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
    'rig_model',
    'sensor_model',
    'write_bag',
    'write_kitti',
]
