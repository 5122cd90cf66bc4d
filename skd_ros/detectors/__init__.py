"""skd_ros.detectors."""
