"""Launch the roll forecaster with the packaged defaults (needs launch_ros)."""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Start the node with config/roll_forecaster.yaml; namespace, sim time, model overridable."""
    config = os.path.join(get_package_share_directory('roll_forecaster'), 'config',
                          'roll_forecaster.yaml')
    arguments = [
        DeclareLaunchArgument('namespace', default_value='', description='node namespace'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='follow /clock (e.g. from replay --clock)'),
        DeclareLaunchArgument('model_path', default_value='',
                              description='TorchScript model; empty: the shipped one'),
        DeclareLaunchArgument('params_file', default_value=config,
                              description='parameter file of the node'),
    ]
    node = Node(
        package='roll_forecaster', executable='node', name='roll_forecaster',
        namespace=LaunchConfiguration('namespace'), output='screen',
        parameters=[LaunchConfiguration('params_file'), {
            'use_sim_time': LaunchConfiguration('use_sim_time'),
            'model_path': LaunchConfiguration('model_path')}])
    return LaunchDescription([*arguments, node])
