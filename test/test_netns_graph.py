"""The graph across two "hosts": turbulence source and WFS in one network namespace, controller and ASM
in another, joined by a veth pair; Fast DDS on UDP only, discovery by multicast over the veth.

Lock-step must stay bit-identical to the in-process loop (as the one-host graph is, test_nodes_graph),
and the slopes must really have crossed the veth (its byte counter). Skipped, with the reason, where
network namespaces cannot be made (not root, no iproute2).
"""

from __future__ import annotations

import numpy as np
import pytest

import contextlib
import os

from netns_support import UDP_ONLY_ENV, discovery_server, namespace_pair, netns_unavailable, start_monitor
from graph_support import domain
from soul_ao.nodes.ros_env import ros_environment
from test_nodes_graph import N_FRAMES, SMALL, TOPICS, cache_env, reference  # noqa: F401  (fixtures)

graph = pytest.importorskip("soul_ao.nodes.graph")
UNAVAILABLE = netns_unavailable()
pytestmark = pytest.mark.skipif(UNAVAILABLE is not None, reason=str(UNAVAILABLE))

HOST_A = ("turbulence_source", "wfs_camera")
HOST_B = ("controller", "asm")


@pytest.mark.parametrize("discovery", ["multicast", "server"])
def test_lockstep_graph_over_two_namespaces_is_bit_identical(cache_env, reference, tmp_path, discovery):  # noqa: F811
    """``multicast``: peers found by multicast over the veth; ``server``: no multicast route (as on a
    network that does not carry it), peers found through a Fast DDS discovery server in namespace a."""
    domain_id = domain()
    out = tmp_path / "monitor.npz"
    with namespace_pair(multicast=discovery == "multicast") as pair, \
            (discovery_server(pair, 11811 + os.getpid() % 1000) if discovery == "server"
             else contextlib.nullcontext({})) as server_env:
        env = {**cache_env, **UDP_ONLY_ENV, **server_env}
        prefix = {**{n: pair.prefix(pair.a) for n in HOST_A}, **{n: pair.prefix(pair.b) for n in HOST_B}}
        tx0 = pair.tx_bytes(pair.a, pair.veth_a)
        monitor = start_monitor(TOPICS, N_FRAMES, out, namespace="/soul", domain_id=domain_id,
                                env={**ros_environment(domain_id), **env}, prefix=pair.prefix(pair.b))
        try:
            assert monitor.stdout.readline().strip() == "subscribed"
            loop = graph.LoopGraph(overrides=SMALL, pacing="lockstep", domain_id=domain_id, max_frames=N_FRAMES,
                                   observers=1, env=env, launch_prefix=prefix)
            with loop:
                finished = loop.wait(120, graph.LOOP_NODES)
                logs = {n: loop.log(n)[-800:] for n in graph.LOOP_NODES}
            assert finished, f"the graph over two namespaces did not run {N_FRAMES} frames in 120 s: {logs}"
            rest, _ = monitor.communicate(timeout=60)
        finally:
            if monitor.poll() is None:
                monitor.kill()
                monitor.wait(10)
        assert monitor.returncode == 0, rest
        crossed = pair.tx_bytes(pair.a, pair.veth_a) - tx0
    seen = np.load(out)
    for topic in TOPICS:
        frames = seen[f"{topic}/frames"].tolist()
        expected = N_FRAMES + (2 if topic == "actuator_positions" else 0)
        assert frames == list(range(expected)), f"{topic}: frames {frames[:5]}..{frames[-3:]}"
        values = seen[f"{topic}/values"]
        if topic in ("residual_modes", "strehl", "modal_command"):
            values = values.reshape(len(frames), -1)
        assert np.array_equal(values.reshape(reference[topic].shape), reference[topic]), topic
    # the slopes (float32, every frame) went from namespace a to b over the veth, at least once each
    slopes_bytes = seen["slopes/values"][0].size * 4 * N_FRAMES
    print(f"veth a->b: {crossed} bytes; the slopes alone: {slopes_bytes}")
    assert crossed > slopes_bytes, (crossed, slopes_bytes)
