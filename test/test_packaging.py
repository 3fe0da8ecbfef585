"""soul_ao installs as a ROS 2 package: `ros2 run soul_ao <node>` resolves after colcon and after pip.

The resolution is ros2run's (ament index marker under an AMENT_PREFIX_PATH entry, then an
executable file named like the node below ``<prefix>/lib/soul_ao``), done by
:func:`soul_ao.nodes.ros_env.find_executable`. The node programs are not started here.
"""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from soul_ao.errors import ParameterError
from soul_ao.nodes.ros_env import (
    AMENT_PREFIX_PATH,
    RosLookupError,
    ament_prefix_path,
    executables,
    find_executable,
    ros_environment,
    unique_domain_id,
)

REPO = Path(__file__).resolve().parents[1]
NODES = ["turbulence_source", "wfs_camera", "controller", "asm", "recorder", "player", "live_view"]
#: The launch file, installed where `ros2 launch soul_ao loop.launch.py` looks (share/soul_ao/launch).
LAUNCH_FILE = "loop.launch.py"
#: What a colcon build of the package needs from the source tree.
SOURCES = ["package.xml", "setup.py", "setup.cfg", "resource", "soul_ao", "config", "launch", "msg_defs"]


def _colcon() -> str | None:
    """The colcon next to this interpreter (the venv's), else the one on PATH."""
    beside = Path(sys.executable).parent / "colcon"
    return str(beside) if beside.is_file() else shutil.which("colcon")


def _installed_in_this_prefix() -> bool:
    """True when soul_ao is pip-installed in this interpreter's environment (not just importable)."""
    # A pip build leaves soul_ao.egg-info in the source tree, and from the repo root that copy is
    # found first: look at every copy of the metadata, not only the first.
    prefix = Path(sys.prefix).resolve()
    return any(
        Path(dist.locate_file("")).resolve().is_relative_to(prefix)
        for dist in importlib.metadata.distributions(name="soul_ao")
    )


def _copy_sources(dest: Path) -> Path:
    """Copy the package sources into ``dest/src/soul_ao`` (no build/, .venv or egg-info)."""
    pkg = dest / "src" / "soul_ao"
    pkg.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc")
    for name in SOURCES:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, pkg / name, ignore=ignore)
        elif src.is_file():
            shutil.copy2(src, pkg / name)
    return pkg


@pytest.mark.skipif(_colcon() is None, reason="colcon not installed (pip install colcon-common-extensions)")
@pytest.mark.parametrize("symlink", [False, True], ids=["install", "symlink-install"])
def test_colcon_build_installs_nodes_where_ros2_run_looks(tmp_path, symlink):
    _copy_sources(tmp_path)
    cmd = [_colcon(), "--log-base", "log", "build", "--base-paths", "src",
           "--build-base", "build", "--install-base", "install", "--event-handlers", "console_direct-"]
    if symlink:
        cmd.append("--symlink-install")
    env = dict(os.environ)
    env.pop(AMENT_PREFIX_PATH, None)
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr

    # What a user's shell sees after `source install/setup.bash`: the package prefix is indexed.
    sourced = subprocess.run(
        ["bash", "-c", f'source "{tmp_path}/install/setup.bash" && printf %s "$AMENT_PREFIX_PATH"'],
        env=env, capture_output=True, text=True, timeout=30,
    )
    assert sourced.returncode == 0, sourced.stderr
    search_path = sourced.stdout
    prefix = tmp_path / "install" / "soul_ao"
    assert str(prefix) in search_path.split(os.pathsep)

    for node in NODES:
        exe = find_executable("soul_ao", node, search_path=search_path)
        assert exe == prefix / "lib" / "soul_ao" / node
        assert exe.is_file() and os.access(exe, os.X_OK)
        # colcon installs the console script itself there (setup.cfg), with the module's main.
        text = exe.read_text()
        assert text.startswith("#!") and f"'{node}'" in text
    # One program per node (no pip launcher duplicated beside it), plus the CLI.
    names = sorted(p.name for p in executables("soul_ao", search_path=search_path))
    assert names == sorted([*NODES, "soul-ao"])
    assert (prefix / "share" / "soul_ao" / "package.xml").is_file()
    assert (prefix / "share" / "soul_ao" / "config").is_dir()
    assert (prefix / "share" / "soul_ao" / "launch" / LAUNCH_FILE).is_file()
    with pytest.raises(RosLookupError, match="no executable 'ros2'"):
        find_executable("soul_ao", "ros2", search_path=search_path)


@pytest.mark.skipif(not _installed_in_this_prefix(), reason="soul_ao is not pip-installed in this environment")
def test_pip_install_gives_ros2_run_layout_in_the_prefix():
    prefix = Path(sys.prefix)
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / "soul_ao"
    assert marker.is_file()
    search_path = ament_prefix_path({})  # nothing sourced: only the venv prefix
    assert search_path == sys.prefix
    for node in NODES:
        exe = find_executable("soul_ao", node, search_path=search_path)
        assert exe == prefix / "lib" / "soul_ao" / node
        assert os.access(exe, os.X_OK)
        # The launcher execs pip's console script of the same name in <prefix>/bin.
        target = prefix / "bin" / node
        assert f'/../../bin/{node}"' in exe.read_text()
        assert os.access(target, os.X_OK)
    assert os.access(prefix / "bin" / "soul-ao", os.X_OK)  # the CLI is on PATH
    assert (prefix / "share" / "soul_ao" / "package.xml").is_file()
    installed = prefix / "share" / "soul_ao" / "launch" / LAUNCH_FILE
    assert installed.read_bytes() == (REPO / "launch" / LAUNCH_FILE).read_bytes()


def test_the_wheel_installs_the_launch_file_where_ros2_launch_looks(tmp_path):
    """The wheel (what ``pip install`` installs) carries ``loop.launch.py`` in its data scheme, for
    ``<prefix>/share/soul_ao/launch``, where ``ros2 launch soul_ao`` finds it."""
    import zipfile

    pkg = _copy_sources(tmp_path)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"),
                            str(pkg)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stdout + built.stderr
    [wheel] = (tmp_path / "dist").glob("soul_ao-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        [launch] = [n for n in names if "/share/soul_ao/launch/" in n]
        assert launch == f"soul_ao-0.1.0.data/data/share/soul_ao/launch/{LAUNCH_FILE}", names
        assert archive.read(launch) == (REPO / "launch" / LAUNCH_FILE).read_bytes()


@pytest.mark.skipif(not _installed_in_this_prefix(), reason="soul_ao is not pip-installed in this environment")
def test_ros_environment_lets_a_child_find_the_package():
    pytest.importorskip("ament_index_python", reason="ament_index_python not installed")
    probe = "from ament_index_python.packages import get_package_prefix as g; print(g('soul_ao'))"
    bare = dict(os.environ)
    bare.pop(AMENT_PREFIX_PATH, None)
    # The PyPI wheels set no AMENT_PREFIX_PATH: without it the lookup fails...
    failed = subprocess.run([sys.executable, "-c", probe], env=bare, capture_output=True, text=True, timeout=60)
    assert failed.returncode != 0 and "AMENT_PREFIX_PATH" in failed.stderr
    # ...and ros_environment() fixes it.
    env = ros_environment(domain_id=unique_domain_id(), base=bare)
    found = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=60)
    assert found.returncode == 0, found.stderr
    assert Path(found.stdout.strip()) == Path(sys.prefix)


def test_ros_environment_settings():
    base = {"AMENT_PREFIX_PATH": "/opt/ros/kilted", "PATH": "/usr/bin"}
    env = ros_environment(domain_id=42, base=base)
    assert env["ROS_DOMAIN_ID"] == "42"
    assert env["PYTHONUNBUFFERED"] == "1"
    assert env["PATH"] == "/usr/bin"
    parts = env[AMENT_PREFIX_PATH].split(os.pathsep)
    assert parts[0] == "/opt/ros/kilted"  # a sourced install keeps precedence
    if (Path(sys.prefix) / "share" / "ament_index").is_dir():
        assert parts[-1] == sys.prefix and env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
    assert "ROS_DOMAIN_ID" not in ros_environment(base=base)
    # A user's RMW choice stands; adding the prefix twice does nothing.
    again = ros_environment(base={**env, "RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"})
    assert again["RMW_IMPLEMENTATION"] == "rmw_cyclonedds_cpp"
    assert again[AMENT_PREFIX_PATH] == env[AMENT_PREFIX_PATH]
    for bad in (-1, 233, 1.0, "7", True):
        with pytest.raises(ParameterError, match="ROS_DOMAIN_ID"):
            ros_environment(domain_id=bad, base=base)
    assert 1 <= unique_domain_id() <= 101


def test_unknown_package_is_a_clear_error(tmp_path):
    with pytest.raises(RosLookupError, match="package 'no_such_pkg' not found"):
        find_executable("no_such_pkg", "controller", search_path=str(tmp_path))
