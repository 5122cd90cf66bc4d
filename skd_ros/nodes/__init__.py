"""ROS 2 nodes (the only modules that import rclpy, besides the node tests).

- ``detector_node``: lifecycle ``skd_detector``, PointCloud2 -> keypoints and descriptors.
- ``registration_node``: lifecycle ``skd_registration``, descriptors -> odometry, pose, /tf.
- ``common``: one-slot mailbox + worker thread, QoS, diagnostics, ``spin`` with autostart.
- ``messages`` and ``odometry``: the wire layout and the pose chain, free of rclpy.
"""
