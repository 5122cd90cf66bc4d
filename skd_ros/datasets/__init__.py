"""skd_ros.datasets."""
