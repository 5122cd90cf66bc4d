"""skd_ros.sim."""
