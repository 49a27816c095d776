"""Build the roll_forecaster ament_python package."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'roll_forecaster'
TOOLS = ['node', 'replay', 'simulate', 'train', 'evaluate', 'export', 'intervals', 'bench', 'demo',
         'view']

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name + '.sim': ['data/*']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.json')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/models', glob('models/*.pt')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='roll_forecaster developers',
    maintainer_email='roll-forecaster@example.com',
    description='Multi-step ship roll forecasting (ConvLSTMPNet) for ROS 2 Jazzy.',
    license='Apache-2.0',
    extras_require={'test': ['pytest', 'pytest-xdist', 'hypothesis']},
    entry_points={
        'console_scripts': [f'{tool} = {package_name}.{tool}:main' for tool in TOOLS],
    },
)
