"""``soul-ao param get|set|load|list NODE ...``: a node's parameters through the standard services.

Works like ``ros2 param``: ``soul-ao param set controller gain_scale 0.5`` (the value is YAML:
``[0.4, 0.4]``, ``true``, ``commissioning``); a refused change prints the node's reason (exit 1).
"""

from __future__ import annotations

import argparse
import sys

import yaml

HELP = "get, set, load or list a running node's parameters (standard ROS 2 parameter services)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="/soul", help="namespace of a relative node name (default /soul)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's)")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the node (default 10)")
    actions = parser.add_subparsers(dest="action", required=True)
    get = actions.add_parser("get", help="print parameter values")
    get.add_argument("node")
    get.add_argument("names", nargs="+")
    set_ = actions.add_parser("set", help="set one parameter (VALUE in YAML syntax)")
    set_.add_argument("node")
    set_.add_argument("name")
    set_.add_argument("value")
    load = actions.add_parser("load", help="set the parameters of a YAML file (ros2 param dump format)")
    load.add_argument("node")
    load.add_argument("file")
    lst = actions.add_parser("list", help="list the node's parameters")
    lst.add_argument("node")


def _coerce(value, current):
    """Make ints floats where the node holds a double (or double array)."""
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, list) and current and isinstance(current[0], float) and isinstance(value, list):
        return [float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in value]
    return value


def main(args: argparse.Namespace) -> int:
    from soul_ao.nodes.param_client import ParamClient, parameters_for_node

    with ParamClient(args.node, namespace=args.namespace, domain_id=args.domain_id, timeout_s=args.timeout) as client:
        if args.action == "get":
            for name, value in client.get(args.names).items():
                print(f"{name}: {value}")
            return 0
        if args.action == "list":
            print("\n".join(client.list()))
            return 0
        if args.action == "set":
            values = {args.name: yaml.safe_load(args.value)}
        else:
            values = parameters_for_node(args.file, client.target)
        current = client.get(list(values))
        values = {k: _coerce(v, current[k]) for k, v in values.items()}
        status = 0
        for name, ok, reason in client.set(values):
            if ok:
                print(f"set {name}: accepted (applied at the next frame; see loop_events)")
            else:
                print(f"set {name}: REFUSED: {reason}", file=sys.stderr)
                status = 1
        return status
