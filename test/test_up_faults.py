"""up_faults without ROS: when a silent node is named, and which dead node is respawned."""

from __future__ import annotations

from types import SimpleNamespace

from soul_ao.commands.up_faults import NEVER_HEARD_S, SILENT_S, Respawner, SilenceWatch
from soul_ao.nodes import exit_codes


def test_a_node_is_named_once_silent_for_silent_s_and_again_when_it_reports():
    watch = SilenceWatch(["/s/a", "/s/b"])
    a0, b0 = {"frame": 10}, {"frame": 11}
    assert watch.update({"/s/a": a0, "/s/b": b0}, 0.0) == []
    b1 = {"frame": 12}
    assert watch.update({"/s/a": a0, "/s/b": b1}, SILENT_S - 0.1) == []         # a: not yet
    [line] = watch.update({"/s/a": a0, "/s/b": b1}, SILENT_S + 0.1)
    assert line.startswith(f"soul-ao up: node /s/a SILENT for {SILENT_S:.0f} s: no diagnostics since frame 10")
    assert watch.update({"/s/a": a0, "/s/b": {"frame": 13}}, SILENT_S + 1.0) == []   # said once
    assert watch.update({"/s/a": {"frame": 11}, "/s/b": {"frame": 14}}, 5.0) == [
        "soul-ao up: node /s/a reports again (frame 11)"]
    # an equal message is not the same message: a new one with the same content still counts
    assert watch.update({"/s/a": {"frame": 11}, "/s/b": {"frame": 14}}, 5.0 + SILENT_S + 0.1) == []


def test_a_node_never_heard_from_is_named_later_and_a_finished_one_never():
    watch = SilenceWatch(["/s/a", "/s/b"], last_frame=99)
    done = {"frame": 99}
    assert watch.update({"/s/b": done}, 0.0) == []
    assert watch.update({"/s/b": done}, NEVER_HEARD_S - 0.1) == []
    [line] = watch.update({"/s/b": done}, NEVER_HEARD_S + 0.1)
    assert "node /s/a SILENT" in line and "no diagnostics yet" in line       # b finished: lingering, silent


def test_which_dead_node_is_respawned():
    node = SimpleNamespace(restarts=0)
    respawner = object.__new__(Respawner)            # (no ROS publisher: only the decision is tested)
    respawner.graph = SimpleNamespace(node=lambda name: node, max_frames=1000)
    respawner.max_respawns = 5
    assert respawner.can_respawn("controller", -9, 500)                         # killed mid-run
    assert respawner.can_respawn("controller", 1, None)                         # crashed before a frame was seen
    assert not respawner.can_respawn("controller", exit_codes.ERROR, 500)       # refused its configuration
    assert not respawner.can_respawn("controller", exit_codes.FINISHED, 500)
    assert not respawner.can_respawn("controller", exit_codes.TEARDOWN_CUT, 500)
    assert not respawner.can_respawn("controller", -9, 999)                     # the run's last frame: all left
    node.restarts = 5
    assert not respawner.can_respawn("controller", -9, 500)                     # at most 5 times
