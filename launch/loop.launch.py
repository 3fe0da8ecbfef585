"""The SOUL loop as ``soul-ao up`` starts it: ``ros2 launch soul_ao loop.launch.py [name:=value ...]``.

Starts turbulence_source, wfs_camera, controller and asm (with ``record:=true`` the recorder, with
``view:=true`` the live view), one process each, with the parameters ``soul-ao up`` gives them for the
same options: the nodes and their parameters come from ``soul_ao.commands.up_graph``, the plan of
``up`` itself. ``ros2 launch soul_ao loop.launch.py --show-args`` lists the arguments (docs/launch.md).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from soul_ao.commands.up_graph import LAUNCH_ARGUMENTS, OBSERVERS_ARGUMENT, PACKAGE, launched_nodes


def _nodes(context):
    """The loop's Node actions for the launch arguments' values (known only once launched)."""
    names = [*LAUNCH_ARGUMENTS, OBSERVERS_ARGUMENT]
    values = {name: LaunchConfiguration(name).perform(context) for name in names}
    return [Node(package=PACKAGE, executable=node.executable, namespace=node.namespace,
                 parameters=[node.parameters], additional_env=node.env, output="screen")
            for node in launched_nodes(values)]


def generate_launch_description():
    arguments = [DeclareLaunchArgument(name, default_value="", description=text)
                 for name, (_, text) in LAUNCH_ARGUMENTS.items()]
    arguments.append(DeclareLaunchArgument(OBSERVERS_ARGUMENT, default_value="0",
                                           description="subscribers of your own the loop waits for before frame 0"))
    return LaunchDescription([*arguments, OpaqueFunction(function=_nodes)])
