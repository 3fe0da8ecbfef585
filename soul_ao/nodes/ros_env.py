"""Make the ROS 2 wheels from PyPI usable, and find node executables the way ``ros2 run`` does.

The PyPI wheels (``requirements-ros.txt``) never set ``AMENT_PREFIX_PATH``, so every ament index
lookup (``get_package_prefix``, and with it ``ros2 run``'s executable search) fails until the
environment's prefix (``sys.prefix``, the venv) is on it. On a sourced ROS 2 install the variable is
already set and this module only appends the venv prefix when that prefix holds an ament index.

The wheels also carry a ``.pth`` file that re-executes every interpreter once to set
``LD_LIBRARY_PATH`` (guarded by ``_ROS_WHEELS_BOOTSTRAP_COMPLETE``); the environment built here is a
copy of ``os.environ``, so child Python processes inherit both and skip that re-exec.

No program named ``ros2`` is provided: ros2cli is not on PyPI, and soul_ao does what it needs of it
through the same APIs (:func:`find_executable` here, parameter services in the nodes).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

from soul_ao.errors import ParameterError, SoulAOError

AMENT_PREFIX_PATH = "AMENT_PREFIX_PATH"
#: Relative path of an ament index package marker below a prefix.
PACKAGE_INDEX = Path("share", "ament_index", "resource_index", "packages")
#: The RMW the PyPI wheels ship (``ros-rmw-fastrtps-cpp``).
DEFAULT_RMW = "rmw_fastrtps_cpp"
#: Largest ROS_DOMAIN_ID a ROS 2 participant accepts (ports stay below 65535).
MAX_DOMAIN_ID = 232


class RosLookupError(SoulAOError, LookupError):
    """A ROS 2 package or executable is not in the ament index (or is ambiguous)."""


def has_ament_index(prefix: str | os.PathLike[str]) -> bool:
    """True when ``prefix`` holds an ament resource index (``share/ament_index/resource_index``)."""
    return Path(prefix, PACKAGE_INDEX).parent.is_dir()


def _with_prefix(search_path: str, prefix: str) -> str:
    """``search_path`` (os.pathsep-separated) with ``prefix`` appended when it is not yet on it."""
    parts = [p for p in search_path.split(os.pathsep) if p]
    resolved = {os.path.realpath(p) for p in parts}
    if os.path.realpath(prefix) not in resolved:
        parts.append(prefix)
    return os.pathsep.join(parts)


def ament_prefix_path(base: Mapping[str, str] | None = None, prefix: str | None = None) -> str:
    """The AMENT_PREFIX_PATH to use: ``base``'s value with ``prefix`` (default ``sys.prefix``) appended.

    The prefix goes last so a sourced workspace overlay keeps precedence over the venv; it is added
    only when it holds an ament index (a venv with the ROS wheels or a pip-installed soul_ao).
    """
    env = os.environ if base is None else base
    current = env.get(AMENT_PREFIX_PATH, "")
    prefix = sys.prefix if prefix is None else prefix
    if not has_ament_index(prefix):
        return current
    return _with_prefix(current, prefix)


def ensure_ament_prefix_path() -> str:
    """Put ``sys.prefix`` on this process's AMENT_PREFIX_PATH (for in-process ament lookups).

    ``ament_index_python`` reads the variable at each call, so this takes effect at once.
    Returns the new value.
    """
    value = ament_prefix_path()
    if value:
        os.environ[AMENT_PREFIX_PATH] = value
    return value


def check_domain_id(domain_id: int) -> int:
    """Return ``domain_id`` if it is a valid ROS_DOMAIN_ID (0..232), else raise ParameterError."""
    if isinstance(domain_id, bool) or not isinstance(domain_id, int):
        raise ParameterError(f"ROS_DOMAIN_ID must be an integer, got {domain_id!r}")
    if not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ParameterError(f"ROS_DOMAIN_ID must be in 0..{MAX_DOMAIN_ID}, got {domain_id}")
    return domain_id


def unique_domain_id(offset: int = 0) -> int:
    """A ROS_DOMAIN_ID in 1..101 derived from this process id, so concurrent test runs differ.

    Domains 1..101 are safe on Linux with the default port mapping; ``offset`` gives a test run
    several distinct domains.
    """
    return 1 + (os.getpid() + offset) % 101


def ros_environment(domain_id: int | None = None, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """An environment for node subprocesses: ``base`` (default ``os.environ``) plus what ROS needs.

    Sets AMENT_PREFIX_PATH (with the venv prefix), ROS_DOMAIN_ID (when ``domain_id`` is given),
    RMW_IMPLEMENTATION=rmw_fastrtps_cpp (only when unset and that RMW is in the ament index, so a
    user's choice on a real install stands) and PYTHONUNBUFFERED=1 (log lines arrive at once).

    Raises:
        ParameterError: ``domain_id`` is not an integer in 0..232.
    """
    env = dict(os.environ if base is None else base)
    search_path = ament_prefix_path(env)
    if search_path:
        env[AMENT_PREFIX_PATH] = search_path
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(check_domain_id(domain_id))
    if not env.get("RMW_IMPLEMENTATION") and _package_prefix(DEFAULT_RMW, search_path) is not None:
        env["RMW_IMPLEMENTATION"] = DEFAULT_RMW
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _package_prefix(package: str, search_path: str) -> str | None:
    """First prefix on ``search_path`` whose ament index lists ``package`` (get_package_prefix's rule)."""
    for prefix in search_path.split(os.pathsep):
        if prefix and Path(prefix, PACKAGE_INDEX, package).is_file():
            return prefix
    return None


def package_prefix(package: str, *, search_path: str | None = None) -> Path:
    """The install prefix of ``package``, as ``ament_index_python.get_package_prefix`` finds it.

    Args:
        package: ROS 2 package name.
        search_path: AMENT_PREFIX_PATH to search; default this process's, with ``sys.prefix`` added.

    Raises:
        RosLookupError: the package is in no prefix of the search path.
    """
    search_path = ament_prefix_path() if search_path is None else search_path
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError:  # no ROS at all: the same rule, written out
        found = _package_prefix(package, search_path)
        if found is None:
            raise RosLookupError(
                f"package '{package}' not found in AMENT_PREFIX_PATH={search_path!r}"
            ) from None
        return Path(found)
    saved = os.environ.get(AMENT_PREFIX_PATH)
    os.environ[AMENT_PREFIX_PATH] = search_path
    try:
        return Path(get_package_prefix(package))
    except (PackageNotFoundError, OSError, ValueError) as err:
        raise RosLookupError(
            f"package '{package}' not found in AMENT_PREFIX_PATH={search_path!r}: {err}"
        ) from err
    finally:
        if saved is None:
            del os.environ[AMENT_PREFIX_PATH]
        else:
            os.environ[AMENT_PREFIX_PATH] = saved


def executables(package: str, *, search_path: str | None = None) -> list[Path]:
    """All executables of ``package``: files with the execute bit below ``<prefix>/lib/<package>``.

    The walk is ros2pkg's ``get_executable_paths``: sorted, skipping folders whose name starts with
    a dot.
    """
    base = package_prefix(package, search_path=search_path) / "lib" / package
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for filename in sorted(filenames):
            path = Path(dirpath, filename)
            if path.is_file() and os.access(path, os.X_OK):
                found.append(path)
    return found


def find_executable(package: str, name: str, *, search_path: str | None = None) -> Path:
    """The program ``ros2 run <package> <name>`` would start.

    Args:
        package: ROS 2 package name (``soul_ao``).
        name: executable name (``controller``).
        search_path: AMENT_PREFIX_PATH to search; default this process's, with ``sys.prefix`` added.

    Raises:
        RosLookupError: the package is not indexed, it has no executable ``name``, or more than one.
    """
    matches = [p for p in executables(package, search_path=search_path) if p.name == name]
    if not matches:
        raise RosLookupError(f"no executable '{name}' found in package '{package}'")
    if len(matches) > 1:
        listed = ", ".join(str(p) for p in matches)
        raise RosLookupError(f"several executables '{name}' in package '{package}': {listed}")
    return matches[0]
