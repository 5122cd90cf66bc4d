# skd_detector parameters (defaults). Use: ros2 run skd_ros skd_detector --ros-args
#   --params-file config/detector.yaml -r points:=/your/lidar/points
# Runtime changes: ros2 param set /skd_detector num_keypoints 256 (validated; applied from the
# next scan). read-only: autostart, qos_reliability, qos_depth.
skd_detector:
  ros__parameters:
    autostart: true             # configure + activate on start; false: wait for `ros2 lifecycle set`
    detector: skd_fast          # skd_fast (SKD's student: online), skd (the paper's), skd_nms,
                                # featnet, random, saliency, elf, iss
    num_keypoints: 512          # keypoints per scan (at most)
    score_threshold: 0.0        # keep keypoints whose score is at least this
    nms_radius: 0.5             # m, non-maximum suppression radius (0: off)
    nms_cell: 0.5               # m, skd_fast: the best point per grid cell of this size (0: off)
    min_vertical_share: 0.15    # skd_fast: flatter 1 m neighbourhoods come last (0: off)
    voxel_size: 0.2             # m, voxel grid before detection (0: off)
    min_range: 0.0              # m
    max_range: 80.0             # m
    max_points: 32768           # random subsample after voxelisation
    num_candidates: 4096        # points scored per scan (SKD is trained at 4096)
    describe_samples: 128       # points per ball of each descriptor (trained at 64)
    describe_radii: [2.0, 4.0]  # m, one 32-D descriptor part per ball radius (trained at 2)
    device: cpu                 # cpu | cuda | cuda:N
    precision: auto             # auto: bf16 where native (AMX, AVX-512 BF16, CUDA) | fp32 | bf16
    featnet_weights: ''         # empty: the shipped skd_ros/weights/featnet.pt (detectors)
    descriptor_weights: ''      # the output descriptors' 3DFeat-Net; empty: featnet_weights
    skd_weights: ''             # empty: the shipped skd_ros/weights/skd.pt (skd, skd_nms)
    skd_fast_weights: ''        # empty: the shipped skd_ros/weights/skd_fast.pt (skd_fast)
    seed: 0
    frame_id: ''                # empty: copy the input frame
    max_input_points: 1000000   # larger clouds are randomly subsampled first (warned, counted)
    qos_reliability: best_effort  # input: best_effort (sensor data) | reliable
    qos_depth: 5
