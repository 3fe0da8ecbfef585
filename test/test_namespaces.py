"""Two graphs in one ROS domain under different namespaces: the helper nodes of ``soul-ao up`` (its
monitor, its parameter gateway) sit in their graph's namespace, so ``ros2 node list`` shows no name
twice (it warns about duplicates, and tools that look a node up by name pick either)."""

from __future__ import annotations

import time
from collections import Counter

import pytest

pytest.importorskip("rclpy")

from soul_ao.nodes.param_client import Participant  # noqa: E402
from graph_support import domain  # noqa: E402


def node_names(observer: Participant, expected: set[str], timeout_s: float) -> Counter:
    """Fully qualified names of the nodes ``observer`` sees, once it sees ``expected`` (or at timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        observer.executor.spin_once(timeout_sec=0.1)
        names = Counter(f"{ns.rstrip('/')}/{name}" for name, ns in observer.node.get_node_names_and_namespaces())
        if expected <= set(names) or time.monotonic() > deadline:
            return names


def test_monitor_and_gateway_of_two_graphs_in_one_domain_have_distinct_names():
    from soul_ao.commands.param import run_request
    from soul_ao.nodes.graph import LoopMonitor
    from soul_ao.nodes.param_gateway import ParamGateway

    d = domain()
    opened = []
    try:
        for ns in ("/graph_a", "/graph_b"):
            opened.append(LoopMonitor(["strehl"], namespace=ns, domain_id=d, keep_values=False))
            opened.append(ParamGateway(run_request, namespace=ns, domain_id=d))
        observer = Participant("observer", d)
        opened.append(observer)
        expected = {f"{ns}/{name}" for ns in ("/graph_a", "/graph_b")
                    for name in ("soul_ao_monitor", "soul_ao_param_gateway")}
        names = node_names(observer, expected, timeout_s=20)
    finally:
        for thing in reversed(opened):
            thing.close()
    assert expected <= set(names), sorted(names)
    assert not [n for n, count in names.items() if count > 1], names
