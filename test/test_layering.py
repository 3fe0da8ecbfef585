"""The package's layers: the physics core, the bags and the live view's messages run without ROS.

The ROS-free modules are imported in a fresh interpreter (another test's rclpy already imported would
hide a dependency), and that interpreter must then hold neither ``rclpy`` nor any ``soul_ao.nodes``
module (the nodes are adapters over these layers, never the other way round).
"""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import soul_ao.bag
import soul_ao.physics

#: Modules that must import without ROS: every module of the physics and bag packages, and the live
#: view's messages.
ROS_FREE = sorted([f"soul_ao.physics.{m.name}" for m in pkgutil.iter_modules(soul_ao.physics.__path__)]
                  + [f"soul_ao.bag.{m.name}" for m in pkgutil.iter_modules(soul_ao.bag.__path__)]
                  + ["soul_ao.live_messages", "soul_ao.config", "soul_ao.system"])

#: Imports each module named on the command line in turn; prints, per module, the rclpy or
#: soul_ao.nodes modules that importing it brought in.
_PROBE = """
import importlib, sys
def ros():
    return {m for m in sys.modules if m == "rclpy" or m.startswith(("rclpy.", "soul_ao.nodes"))}
for name in sys.argv[1:]:
    before = ros()
    importlib.import_module(name)
    if ros() - before:
        print(name, "->", " ".join(sorted(ros() - before)))
"""


def _probe(modules: list[str]) -> str:
    probe = subprocess.run([sys.executable, "-c", _PROBE, *modules], capture_output=True, text=True, timeout=300)
    assert probe.returncode == 0, f"importing {modules} failed:\n{probe.stderr}"
    return probe.stdout.strip()


def test_ros_free_modules_import_neither_rclpy_nor_the_nodes() -> None:
    found = _probe(ROS_FREE)
    assert found == "", f"modules that must stay ROS-free import:\n{found}"


def test_the_probe_sees_a_node_module() -> None:
    """The check above can fail: a node module, imported the same way, is seen."""
    assert _probe(["soul_ao.live_messages", "soul_ao.nodes.live_view"]).startswith("soul_ao.nodes.live_view -> ")
