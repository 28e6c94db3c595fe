from setuptools import find_packages, setup

package_name = 'aqm_plant'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # the packet model's C++ helper (compiled at run time through the ns-3 bindings) and the
    # Linux model's data plane (compiled with the system C compiler on first use)
    package_data={package_name: ['*.cpp', '*.c']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='AQM stack maintainers',
    maintainer_email='aqm-stack@example.org',
    description='Router queue fed by N TCP flows: fluid (Misra-Gong-Towsley) and per-flow models, as a ROS 2 node publishing q(t).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'aqm_plant = aqm_plant.node:main',
        ],
    },
)
