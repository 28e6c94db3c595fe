from setuptools import find_packages, setup

package_name = 'aqm_common'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # the Fast DDS participant profile of aqm run's own process (aqm_common.rosenv.DISCOVERY_PROFILE)
    package_data={package_name: ['fastdds_discovery.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='AQM stack maintainers',
    maintainer_email='aqm-stack@example.org',
    description='Shared pieces of the AQM stack: parameter specs, topic contract, ROS glue.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
        ],
    },
)
