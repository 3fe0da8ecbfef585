"""rosbag2 ``ros2msg`` schema texts and RIHS01 type hashes, built from the ``.msg`` files in ``msg_defs/``.

The schema text follows rosbag2's ``LocalMessageDefinitionSource``: the root ``.msg`` text, then for
each dependency (depth first, dependencies of one type in sorted order, each type once) a newline, a
line of 80 ``=``, ``MSG: pkg/Type`` and that type's text. The hash follows REP-2011: sha256 over the
JSON type description (fields only, no constants or defaults, referenced types sorted by name), as
``rosidl_generator_type_description`` computes it, so it matches the hashes rmw offers at run time.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from soul_ao.errors import BagError

MSG_DEFS_DIR = Path(__file__).resolve().parents[2] / "msg_defs"
"""Folder holding ``<pkg>/msg/<Type>.msg`` definitions (ROS 2 Kilted field lines)."""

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
def _read_msg_cached(type_name: str, msg_dir: str) -> str:
    path = _msg_path(type_name, Path(msg_dir))
    try:
        return path.read_text(encoding="utf-8")
    except OSError as err:
        raise BagError(f"no .msg definition for {type_name!r}: cannot read {path} ({err})") from err


def msg_text(type_name: str, msg_dir: Path | None = None) -> str:
    """Return the raw .msg text of ``type_name`` from ``msg_dir`` (default ``msg_defs/``)."""
    return _read_msg_cached(normalize_type(type_name), str(msg_dir or MSG_DEFS_DIR))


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


def type_hash(type_name: str, msg_dir: Path | None = None) -> str:
    """Return the ``RIHS01_<sha256>`` type description hash of ``type_name`` (REP-2011)."""
    text = json.dumps(type_description(type_name, msg_dir))
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


FLOAT32_MULTI_ARRAY = "std_msgs/msg/Float32MultiArray"
PARAMETER_EVENT = "rcl_interfaces/msg/ParameterEvent"
LOG = "rcl_interfaces/msg/Log"
