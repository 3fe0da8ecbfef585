"""``soul-ao param get|set|load|list NODE ...``: a node's parameters through the standard services.

Works like ``ros2 param``: ``soul-ao param set controller gain_scale 0.5`` (the value is YAML:
``[0.4, 0.4]``, ``true``, ``commissioning``; for a floating-point parameter ``nan``, ``inf`` and
``1e-3`` are numbers; one value for a per-mode array, ``gain 0.3``, sets every mode). Exit codes: 0 done; 1 the node refused the change (its reason printed);
2 a parameter the node does not have (the ones it has are listed), a value of the wrong type (said
in words), or no such node within ``--timeout``.

While ``soul-ao up`` runs (same namespace and ROS domain) the call goes through its gateway, a client
that the nodes have discovered already (~0.1 s a call); else this process talks to the node itself
and first waits to be discovered (0.05-1 s, more participants when the first is not answered; see
:mod:`soul_ao.nodes.param_client`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any, TextIO

import yaml

HELP = "get, set, load or list a running node's parameters (standard ROS 2 parameter services)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="/soul", help="namespace of a relative node name (default /soul)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's)")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the node (default 10)")
    parser.add_argument("--direct", action="store_true",
                        help="talk to the node from this process even where soul-ao up's gateway runs")
    parser.add_argument("--timing", action="store_true", help="print where the call's time went (on stderr)")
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


def parse_value(text: str) -> Any:
    """A command-line value as YAML (``0.5``, ``[0.4, 0.4]``, ``true``); text that is not YAML stays text."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def request_of(args: argparse.Namespace) -> dict[str, Any]:
    """The call as a JSON-able request (what the gateway of ``soul-ao up`` takes)."""
    request: dict[str, Any] = {"action": args.action, "node": args.node, "timeout": args.timeout}
    if args.action == "get":
        request["names"] = list(args.names)
    elif args.action == "set":
        request["name"], request["value"] = args.name, args.value
    elif args.action == "load":
        request["file"] = os.path.abspath(args.file)
    return request


def run_request(client: Any, request: dict[str, Any], out: TextIO, err: TextIO) -> int:
    """Run one request with ``client`` (a ParamClient), printing to ``out``/``err``; the exit code."""
    from soul_ao.nodes.param_client import parameters_for_node

    action = request["action"]
    if action == "get":
        for name, value in client.get(request["names"]).items():
            print(f"{name}: {'(declared, no value)' if value is None else value}", file=out)
        return 0
    if action == "list":
        print("\n".join(client.list()), file=out)
        return 0
    if action == "set":
        values = {request["name"]: parse_value(request["value"])}
    else:
        values = parameters_for_node(request["file"], client.target)
    status = 0
    for name, ok, reason in client.set(values):
        if ok:
            every = f"{values[name]!r} for each of its {client.expanded[name]} values, " \
                if name in client.expanded else ""
            print(f"set {name}: accepted ({every}applied at the next frame; see loop_events)", file=out)
        else:
            print(f"set {name}: REFUSED by {client.target}: {reason}", file=err)
            status = 1
    return status


def main(args: argparse.Namespace) -> int:
    from soul_ao.nodes.param_client import ParamClient
    from soul_ao.nodes.param_gateway import ask_gateway

    t0 = time.perf_counter()
    request = request_of(args)
    if not args.direct:
        answer = ask_gateway(request, namespace=args.namespace, domain_id=args.domain_id, timeout_s=args.timeout)
        if answer is not None:
            sys.stdout.write(answer.get("out", ""))
            sys.stderr.write(answer.get("err", ""))
            if args.timing:
                print(f"param: {time.perf_counter() - t0:.3f} s in all, through soul-ao up's gateway", file=sys.stderr)
            return int(answer.get("rc", 2))
    client = ParamClient(args.node, namespace=args.namespace, domain_id=args.domain_id, timeout_s=args.timeout)
    try:
        return run_request(client, request, sys.stdout, sys.stderr)
    finally:
        client.close()
        if args.timing:
            t = client.timings
            print(f"param: {time.perf_counter() - t0:.3f} s in all, direct: start {t.get('start', 0):.3f} s, "
                  f"discovery of {client.target} {t.get('discovery', float('nan')):.3f} s "
                  f"({t.get('participants', 0):g} participants)", file=sys.stderr)
