"""skd_ros.tools."""
