"""Build script: ament_python layout for colcon, and a plain pip-installable package."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'skd_ros'

ROS_WHEELS = [
    'ros-jazzy-rclpy',
    'ros-jazzy-common-interfaces',
    'ros-jazzy-nav-msgs',
    'ros-jazzy-diagnostic-msgs',
    'ros-jazzy-lifecycle-msgs',
    'ros-jazzy-rmw-fastrtps-cpp',
]

setup(
    name=PACKAGE,
    version='0.1.0',
    description='SKD salient keypoint detection and 3DFeat-Net descriptors for LiDAR, on ROS 2',
    license='MIT',
    python_requires='>=3.10',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['weights/*.pt', 'weights/*.md']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml') + glob('config/*.xml')),
    ],
    install_requires=[
        'numpy>=1.24',
        'pyyaml>=6',
        'torch>=2.2',
        'numba>=0.60',  # the CPU kernels (skd_ros.nn.kernels)
        'threadpoolctl>=3.1',  # the nodes keep numpy's BLAS to one thread
        'open3d>=0.18',
        'rosbags>=0.10',
        'mcap>=1.1',
        'zstandard>=0.20',  # mcap's chunk compression: map_file names its errors
        'tqdm>=4.60',
        'matplotlib>=3.7',
    ],
    extras_require={
        'ros': ROS_WHEELS,
        'test': ['pytest>=7', 'mcap-ros2-support>=0.5', 'ruff>=0.6'],
    },
    zip_safe=False,  # numba caches its compiled kernels beside the sources
    maintainer='skd_ros maintainers',
    maintainer_email='skd-ros@example.com',
    entry_points={
        'console_scripts': [
            'skd_detector = skd_ros.nodes.detector_node:main',
            'skd_registration = skd_ros.nodes.registration_node:main',
            'skd_replay = skd_ros.tools.replay:main',
            'skd_train = skd_ros.tools.train:main',
            'skd_simulate = skd_ros.tools.simulate:main',
            'skd_bench = skd_ros.tools.bench:main',
            'skd_odometry_eval = skd_ros.tools.odometry_eval:main',
            'skd_map = skd_ros.tools.map:main',
            'skd_demo = skd_ros.nodes.demo:main',
        ],
    },
)
