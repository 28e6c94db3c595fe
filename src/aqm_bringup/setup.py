import glob
import os

from setuptools import find_packages, setup

package_name = 'aqm_bringup'
# the workspace's parameter files (config/ at the repository root) go to share/aqm_bringup/config
_here = os.path.dirname(os.path.abspath(__file__))
config_files = sorted(os.path.relpath(f, _here)
                      for f in glob.glob(os.path.join(_here, '..', '..', 'config', '*.yaml')))
# the calibrations of aqm calibrate that aqm compare's packet profile is designed from
calibration_files = sorted(os.path.relpath(f, _here) for f in
                           glob.glob(os.path.join(_here, '..', '..', 'config', 'calibration', '*.json')))

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', config_files),
        ('share/' + package_name + '/config/calibration', calibration_files),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='AQM stack maintainers',
    maintainer_email='aqm-stack@example.org',
    description='Brings the AQM stack up and runs experiments on it: the aqm command line, the '
                'in-process closed loop, ROS runs with MCAP recordings, metrics, reports, figures.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'aqm = aqm_bringup.cli:main',
            # the three nodes in one process on one executor (aqm_bringup/stack.py)
            'aqm_stack = aqm_bringup.stack:main',
        ],
    },
)
