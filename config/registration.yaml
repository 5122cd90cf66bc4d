# skd_registration parameters (defaults). Use: ros2 run skd_ros skd_registration --ros-args
#   --params-file config/registration.yaml
# read-only: autostart, icp_refine, qos_reliability, points_qos_reliability, qos_depth, publish_tf,
# mapping, map_file, map_save_path, descriptor_weights, map_frame.
skd_registration:
  ros__parameters:
    autostart: true
    # RANSAC, the evaluation protocol's numbers
    inlier_threshold: 1.0       # m
    confidence: 0.99
    min_iterations: 10
    max_iterations: 10000
    seed: 0
    solver: ransac              # ransac | kiss_matcher (KISS-Matcher's pruning + GNC-TLS solver)
    mutual: true                # mutual nearest-neighbour matches only (false: the protocol's)
    # failure policy
    min_inliers: 14             # fewer distinct inliers: failed registration
    min_inlier_ratio: 0.02      # lower inlier ratio: failed registration
    min_keypoint_overlap: 0.2   # fewer keypoints within 0.5 m of reference keypoints: failed
    min_cloud_overlap: 0.1      # icp_refine: fewer voxels within 0.3 m of the reference: failed
    on_failure: constant_velocity  # hold | constant_velocity (pose predicted for a failed scan)
    max_failures: 3             # re-anchor the reference after this many failures in a row
    # reference scan
    match_to: previous          # previous | keyframe
    keyframe_distance: 2.0      # m (keyframe mode)
    keyframe_angle_deg: 10.0    # deg (keyframe mode)
    # ICP on the raw clouds (subscribes to `points`)
    icp_refine: false
    icp_max_distance: 1.0       # m
    icp_voxel_size: 0.3         # m
    # the keypoint map (skd_ros.mapping): build one with loops closed, or localise in a saved one
    mapping: false              # keyframes + loop closure -> skd/map/pose, skd/map/loops
    map_file: ''                # a saved map (.mcap): localise every scan in it (no initial guess)
    map_save_path: ''           # mapping: write the map here on deactivation
    descriptor_weights: ''      # the detector node's describing network (checked on map_file)
    map_frame: map
    # frames and transport
    odom_frame: odom
    base_frame: ''              # empty: the input (sensor) frame
    publish_tf: true            # needs tf2_msgs (not in the PyPI wheels: then /tf is off)
    qos_reliability: reliable   # skd/descriptors subscription
    points_qos_reliability: best_effort  # raw points (icp_refine)
    qos_depth: 5
