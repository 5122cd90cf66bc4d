"""The keypoint map: keyframes kept, found again, closed into loops and localised against.

- ``keyframes``: ``Keyframe`` and ``KeypointMap`` (what a map holds) and when a scan becomes one.
- ``map_file``: a map as one mcap file of standard messages (PointCloud2 + PoseStamped).
- ``place``: place recognition, a global descriptor per keyframe from its local descriptors.
- ``loops``: loop candidates verified by registration, and the pose graph (Open3D) they enter.
- ``localise``: every scan localised in a saved map with no initial guess, tracked from there.

No rclpy: the nodes and ``skd_map`` are thin shells over these.
"""
