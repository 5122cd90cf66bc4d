"""skd_ros.nodes."""
