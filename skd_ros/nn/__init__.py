"""skd_ros.nn."""
