"""rosbag2 ``ros2msg`` schema texts and RIHS01 type hashes, built from the installed ``.msg`` files.

Definitions come, as ``ros2 bag record`` takes them, from the ``share/<pkg>/msg/<Type>.msg`` files
of the installed ROS packages (found through the ament index when ``AMENT_PREFIX_PATH`` is set, else
beside the importable Python package, as the ROS wheels install them), embedded verbatim, upstream
comments included. Without ROS installed, ``msg_defs/`` holds verbatim copies of the Kilted files of
the types soul_ao records. (soul_ao's frame convention for ``Float32MultiArray`` is documented in
:mod:`soul_ao.frame_messages`, not in the schema text.)

The schema text follows rosbag2's ``LocalMessageDefinitionSource``: the root ``.msg`` text, then for
each dependency (depth first, dependencies of one type in sorted order, each type once) a newline, a
line of 80 ``=``, ``MSG: pkg/Type`` and that type's text. The hash follows REP-2011: sha256 over the
JSON type description (fields only, no constants or defaults, referenced types sorted by name), as
``rosidl_generator_type_description`` computes it, so it matches the hashes rmw offers at run time.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import re
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from soul_ao.errors import BagError

MSG_DEFS_DIR = Path(__file__).resolve().parents[2] / "msg_defs"
"""Folder holding ``<pkg>/msg/<Type>.msg`` definitions (verbatim copies of the ROS 2 Kilted files)."""

SCHEMA_ENCODING = "ros2msg"
DELIMITER = "=" * 80

# rosbag2: MSG_FIELD_TYPE_REGEX, the first word of each non-comment line is a field type.
_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")

PRIMITIVE_TYPES = frozenset(
    {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
     "int32", "uint32", "int64", "uint64", "string", "wstring"}
)

# type_description_interfaces/msg/FieldType ids (REP-2011). In .msg files `char` is uint8.
_TYPE_IDS = {
    "int8": 2, "uint8": 3, "char": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7,
    "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "bool": 15, "byte": 16,
    "string": 17, "wstring": 18,
}
_NESTED = 1
_BOUNDED_STRING = 21
_BOUNDED_WSTRING = 22
_ARRAY, _BOUNDED_SEQ, _UNBOUNDED_SEQ = 48, 96, 144

_FIELD_RE = re.compile(
    r"^(?P<type>[a-zA-Z0-9_/]+)(?:<=(?P<strcap>\d+))?(?:\[(?P<arr>(?:<=)?\d*)\])?\s+"
    r"(?P<name>[a-zA-Z][a-zA-Z0-9_]*)\s*(?P<rest>.*)$"
)


@dataclass(frozen=True)
class MsgField:
    """One field of a .msg definition."""

    name: str
    base_type: str  # primitive name or normalized 'pkg/msg/Type'
    string_capacity: int  # 0: unbounded
    array: str | None  # None: scalar, '': unbounded sequence, 'N': array, '<=N': bounded sequence


def normalize_type(type_name: str, package: str | None = None) -> str:
    """Return ``pkg/msg/Type`` for ``pkg/Type``, ``pkg/msg/Type`` or (with ``package``) ``Type``."""
    parts = type_name.split("/")
    if len(parts) == 3:
        return type_name
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 1 and package:
        return f"{package}/msg/{parts[0]}"
    raise BagError(f"message type {type_name!r}: expected 'pkg/msg/Type' or 'pkg/Type'")


def _msg_path(type_name: str, msg_dir: Path) -> Path:
    pkg, ns, name = normalize_type(type_name).split("/")
    return msg_dir / pkg / ns / f"{name}.msg"


@lru_cache(maxsize=None)
def installed_share_dir(package: str) -> Path | None:
    """The installed ``share/<package>`` folder of a ROS package, or None when it is not installed.

    The ament index is asked first (``AMENT_PREFIX_PATH``, a sourced ROS install); else, when the
    package's Python module is importable (the ROS wheels, a ROS install not sourced), the ``share``
    folder of the prefix it is installed under; else ``<sys.prefix>/share/<package>``.
    """
    if os.environ.get("AMENT_PREFIX_PATH"):
        try:
            from ament_index_python.packages import get_package_share_directory

            return Path(get_package_share_directory(package))
        except Exception:  # PackageNotFoundError, or ament_index_python missing
            pass
    candidates: list[Path] = []
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        here = Path(spec.origin).resolve().parent
        candidates += [parent / "share" / package for parent in list(here.parents)[:5]]
    candidates.append(Path(sys.prefix) / "share" / package)
    for share in candidates:
        if (share / "package.xml").is_file() or (share / "msg").is_dir():
            return share
    return None


def definition_path(type_name: str, msg_dir: Path | None = None) -> Path:
    """The ``.msg`` file that defines ``type_name``: the installed one, else ``msg_defs/``'s.

    With ``msg_dir`` given, that folder only.
    """
    if msg_dir is not None:
        return _msg_path(type_name, Path(msg_dir))
    pkg, ns, name = normalize_type(type_name).split("/")
    share = installed_share_dir(pkg)
    if share is not None and (share / ns / f"{name}.msg").is_file():
        return share / ns / f"{name}.msg"
    return _msg_path(type_name, MSG_DEFS_DIR)


@lru_cache(maxsize=None)
def _read_msg_cached(path: str, type_name: str) -> str:
    try:
        with open(path, encoding="utf-8", newline="") as f:  # verbatim: line endings kept
            return f.read()
    except OSError as err:
        raise BagError(f"no .msg definition for {type_name!r}: cannot read {path} ({err})") from err


def msg_text(type_name: str, msg_dir: Path | None = None) -> str:
    """Return the raw .msg text of ``type_name`` (see :func:`definition_path` for where it comes from)."""
    type_name = normalize_type(type_name)
    return _read_msg_cached(str(definition_path(type_name, msg_dir)), type_name)


def _dependencies(text: str, package: str) -> list[str]:
    """Field types of ``text`` that are messages, as rosbag2 names them (``pkg/Type``), sorted."""
    deps: set[str] = set()
    for match in _FIELD_TYPE_RE.finditer(text):
        typ = match.group(1)
        if typ in PRIMITIVE_TYPES:
            continue
        deps.add(typ if "/" in typ else f"{package}/{typ}")
    return sorted(deps)


def message_definition(type_name: str, msg_dir: Path | None = None) -> str:
    """Return the full ``ros2msg`` schema text for ``type_name`` as rosbag2 writes it.

    Raises:
        BagError: a definition file of the type or of a dependency is missing.
    """
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise BagError(f"message type {type_name!r}: dependency recursion too deep")
        text = msg_text(name, msg_dir)
        result = text
        for dep in _dependencies(text, normalize_type(name).split("/")[0]):
            if dep not in seen:
                seen.add(dep)
                result += f"\n{DELIMITER}\nMSG: {dep}\n" + append(dep, depth - 1)
        return result

    return append(type_name, 50)


def parse_msg(text: str, package: str) -> list[MsgField]:
    """Parse the field lines of a .msg text (comments, constants and blank lines skipped)."""
    fields: list[MsgField] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        match = _FIELD_RE.match(line)
        if match is None:
            raise BagError(f"{package}: cannot parse .msg line {raw!r}")
        if match.group("rest").startswith("="):
            continue  # constant
        base = match.group("type")
        if base not in PRIMITIVE_TYPES:
            base = normalize_type(base, package)
        fields.append(
            MsgField(
                name=match.group("name"),
                base_type=base,
                string_capacity=int(match.group("strcap") or 0),
                array=match.group("arr"),
            )
        )
    return fields


def _field_description(field: MsgField) -> dict:
    if field.base_type in PRIMITIVE_TYPES:
        if field.base_type in ("string", "wstring") and field.string_capacity:
            tid = _BOUNDED_STRING if field.base_type == "string" else _BOUNDED_WSTRING
        else:
            tid = _TYPE_IDS[field.base_type]
        nested = ""
    else:
        tid = _NESTED
        nested = field.base_type
    capacity = 0
    if field.array is not None:
        if field.array == "":
            tid += _UNBOUNDED_SEQ
        elif field.array.startswith("<="):
            tid += _BOUNDED_SEQ
            capacity = int(field.array[2:])
        else:
            tid += _ARRAY
            capacity = int(field.array)
    return {
        "name": field.name,
        "type": {
            "type_id": tid,
            "capacity": capacity,
            "string_capacity": field.string_capacity,
            "nested_type_name": nested,
        },
    }


def type_description(type_name: str, msg_dir: Path | None = None) -> dict:
    """Return the hashable REP-2011 type description (dict) of ``type_name``."""
    structs: dict[str, dict] = {}

    def visit(name: str) -> None:
        if name in structs:
            return
        fields = parse_msg(msg_text(name, msg_dir), name.split("/")[0])
        if not fields:
            fields = [MsgField("structure_needs_at_least_one_member", "uint8", 0, None)]
        structs[name] = {"type_name": name, "fields": [_field_description(f) for f in fields]}
        for field in fields:
            if field.base_type not in PRIMITIVE_TYPES:
                visit(field.base_type)

    root = normalize_type(type_name)
    visit(root)
    return {
        "type_description": structs[root],
        "referenced_type_descriptions": [s for n, s in sorted(structs.items()) if n != root],
    }


def installed_type_hash(type_name: str) -> str | None:
    """The RIHS01 hash rosidl generated for ``type_name`` (``share/<pkg>/msg/<Type>.json``), or None."""
    pkg, ns, name = normalize_type(type_name).split("/")
    share = installed_share_dir(pkg)
    if share is None:
        return None
    try:
        with open(share / ns / f"{name}.json", encoding="utf-8") as f:
            hashes = json.load(f).get("type_hashes", [])
    except (OSError, ValueError, AttributeError):
        return None
    wanted = normalize_type(type_name)
    return next((h.get("hash_string") for h in hashes if isinstance(h, dict) and h.get("type_name") == wanted), None)


def computed_type_hash(type_name: str, msg_dir: Path | None = None) -> str:
    """The ``RIHS01_<sha256>`` hash of ``type_name`` computed from its .msg text (REP-2011)."""
    text = json.dumps(type_description(type_name, msg_dir))
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def type_hash(type_name: str, msg_dir: Path | None = None) -> str:
    """Return the ``RIHS01_<sha256>`` type description hash of ``type_name`` (REP-2011).

    The installed package's generated hash when there is one (and ``msg_dir`` is not given), else
    the hash computed from the definition text.
    """
    if msg_dir is None:
        installed = installed_type_hash(type_name)
        if installed:
            return installed
    return computed_type_hash(type_name, msg_dir)


FLOAT32_MULTI_ARRAY = "std_msgs/msg/Float32MultiArray"
PARAMETER_EVENT = "rcl_interfaces/msg/ParameterEvent"
LOG = "rcl_interfaces/msg/Log"
