"""The shipped Fast DDS profile for multi-MB clouds loads and gives a large shared-memory segment.

Fast DDS ignores a profile it cannot parse (it logs and keeps its defaults), so the test reads
the segment the participant really creates in /dev/shm.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from ros_helpers import random_domain

PROFILE = Path(__file__).resolve().parents[1] / 'config' / 'fastdds_large_clouds.xml'
SHM = Path('/dev/shm')

# Starts one rclpy participant with a publisher and prints the sizes of the segments it added.
SEGMENT_PROBE = """
import json, os, time
import rclpy
from std_msgs.msg import String
before = set(os.listdir('/dev/shm'))
rclpy.init()
node = rclpy.create_node('fastdds_profile_probe')
node.create_publisher(String, 'probe', 10)
time.sleep(0.5)
new = [f for f in set(os.listdir('/dev/shm')) - before
       if f.startswith('fastrtps_') and 'port' not in f and not f.endswith('_el')]
print(json.dumps([os.path.getsize('/dev/shm/' + f) for f in new]))
node.destroy_node()
rclpy.shutdown()
"""


def _segments(profile: Path | None) -> list[int]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(random_domain()))
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    if profile is not None:
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
    done = subprocess.run(
        [sys.executable, '-c', SEGMENT_PROBE], env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not SHM.is_dir(), reason='no /dev/shm: Fast DDS has no shared memory here')
def test_profile_gives_a_32_mb_shared_memory_segment():
    default = _segments(None)
    large = _segments(PROFILE)
    assert default and max(default) < 1 << 20  # Fast DDS's own: 512 KB
    assert large and min(large) >= 32 << 20
