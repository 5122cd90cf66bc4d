"""ROS 2 nodes (the only modules that import rclpy, besides the node tests).

- ``detector_node``: lifecycle ``skd_detector``, PointCloud2 -> keypoints and descriptors.
- ``registration_node``: lifecycle ``skd_registration``, descriptors -> odometry, pose, /tf.
- ``common``: one-slot mailbox + worker thread, QoS, diagnostics, ``spin`` with autostart.
- ``messages`` and ``odometry``: the wire layout and the pose chain, free of rclpy.

A node shares the cores with DDS, the publishers and the other nodes, so torch's OpenMP threads
sleep between parallel regions instead of spinning (``OMP_WAIT_POLICY=PASSIVE``, set here, before
any node module loads torch; an environment that sets it wins). On 2 cores at 10 Hz that halved
the detector's CPU use and its stage times.
"""

import os

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
