"""skd_ros: SKD salient keypoints and 3DFeat-Net descriptors for LiDAR point clouds."""

__version__ = '0.1.0'
