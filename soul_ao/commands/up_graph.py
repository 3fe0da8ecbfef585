"""The graph ``soul-ao up`` starts, from its own arguments or from the launch file's.

:func:`loop_graph` turns ``up``'s parsed arguments into the :class:`~soul_ao.nodes.graph.LoopGraph`
it runs: its processes and each node's parameters. ``launch/loop.launch.py`` (``ros2 launch soul_ao
loop.launch.py``) starts the nodes of :func:`launched_nodes`, which writes its launch arguments as
``up``'s command-line words, parses them with ``up``'s parser and plans the graph with
:func:`loop_graph`: ``ros2 launch`` and ``soul-ao up`` start the same nodes with the same parameters,
and the launch arguments take ``up``'s defaults, because there is one plan for both.
"""

from __future__ import annotations

import argparse
import shlex
from dataclasses import dataclass
from typing import Any, Mapping

from soul_ao.nodes import scheduling

#: SCHED_FIFO priority of the loop under --pacing realtime when --rt-priority is not given (the
#: physics depends on every deadline: a real RTC's loop threads run real-time). Lock-step pacings
#: default to normal scheduling: their physics never depends on the machine, and at real-time
#: priority a lock-step loop running flat out would leave the machine only the kernel's 5 %.
REALTIME_DEFAULT_PRIORITY = 20

#: --compose: how the loop nodes share processes (ROS 2 composition, see soul_ao.nodes.composed).
COMPOSITIONS: dict[str, Any] = {"none": False, "two": [("turbulence_source", "wfs_camera"), ("controller", "asm")],
                                "one": True}

#: The ROS package whose executables the launch file starts (``ros2 run soul_ao <node>``).
PACKAGE = "soul_ao"

#: Launch argument -> (``up``'s option, what it is). A value left empty is not given to ``up``:
#: the argument takes ``up``'s default. Flags (``record``, ``view``) are ``true`` or ``false``.
LAUNCH_ARGUMENTS: dict[str, tuple[str, str]] = {
    "config": ("--config", "YAML file over the default configuration (default: the built-in one)"),
    "overrides": ("--set", "configuration overrides KEY=VALUE, separated by spaces"),
    "namespace": ("--namespace", "ROS namespace of every node and topic (default /soul)"),
    "pacing": ("--pacing", "paced (default), lockstep or realtime"),
    "frames": ("--frames", "the nodes stop after N frames (default 0: run until stopped)"),
    "rt_priority": ("--rt-priority", "SCHED_FIFO priority of the loop nodes (default 20 with realtime pacing, else 0)"),
    "record": ("--record", "true: also start the recorder node"),
    "output": ("--output", "the bag directory the recorder creates (implies record)"),
    "view": ("--view", "true: also start the live view (Foxglove WebSocket)"),
    "view_port": ("--view-port", "live view port (default 8765)"),
    "view_host": ("--view-host", "live view address (default 127.0.0.1)"),
}
#: Launch arguments that are not ``up``'s: subscribers of one's own (a monitor) the loop waits for before frame 0.
OBSERVERS_ARGUMENT = "observers"
#: Launch arguments that are flags.
FLAGS = ("record", "view")


def rt_priority(args: argparse.Namespace) -> int:
    """``--rt-priority``, or its default for the pacing when not given."""
    if args.rt_priority is not None:
        return args.rt_priority
    return REALTIME_DEFAULT_PRIORITY if args.pacing == "realtime" else scheduling.NORMAL


def loop_graph(args: argparse.Namespace, affinity: Mapping[str, tuple[int, ...]],
               node_parameters: Mapping[str, dict[str, Any]], *, observers: int = 0) -> Any:
    """The :class:`~soul_ao.nodes.graph.LoopGraph` of ``up``'s parsed ``args`` (not started).

    Args:
        args: ``up``'s arguments, ``rt_priority`` resolved (:func:`rt_priority`).
        affinity: process name -> CPUs (``--cpu``, checked).
        node_parameters: per-node parameters of a recording (``up_recording.recording_parameters``).
        observers: processes besides the nodes that the loop waits for before frame 0.
    """
    from soul_ao.commands.up import view_parameters
    from soul_ao.nodes.graph import LoopGraph

    graph = LoopGraph(args.config, args.overrides, namespace=args.namespace, pacing=args.pacing,
                      rt_priority=args.rt_priority, cpus=dict(affinity),
                      recorder_composed=args.compose != "none",
                      domain_id=args.domain_id, with_recorder=args.record, max_frames=args.frames,
                      composed=COMPOSITIONS[args.compose], node_parameters=dict(node_parameters),
                      observers=observers)
    if args.without:
        graph.nodes = [n for n in graph.nodes if n.name != args.without]
    if args.view:
        graph.add_node("live_view", parameters=view_parameters(args))
    return graph


@dataclass(frozen=True)
class LaunchedNode:
    """One node of the launch file: ``ros2 run soul_ao <executable>`` under ``namespace`` with ``parameters``."""

    executable: str
    namespace: str
    parameters: dict[str, Any]
    env: dict[str, str]


def up_words(values: Mapping[str, str]) -> list[str]:
    """``up``'s command-line words for the launch arguments ``values`` (empty ones left out).

    Raises:
        ValueError: an unknown launch argument, or a flag that is neither true nor false.
    """
    unknown = set(values) - set(LAUNCH_ARGUMENTS) - {OBSERVERS_ARGUMENT}
    if unknown:
        raise ValueError(f"unknown launch argument(s) {sorted(unknown)}; known: "
                         f"{', '.join([*LAUNCH_ARGUMENTS, OBSERVERS_ARGUMENT])}")
    words: list[str] = []
    for name, (option, _) in LAUNCH_ARGUMENTS.items():
        value = str(values.get(name, "")).strip()
        if not value:
            continue
        if name in FLAGS:
            if value.lower() not in ("true", "false"):
                raise ValueError(f"launch argument {name}:={value}: true or false")
            words += [option] if value.lower() == "true" else []
        elif name == "overrides":
            words += [w for override in shlex.split(value) for w in (option, override)]
        else:
            words += [option, value]
    return words


def launched_nodes(values: Mapping[str, str]) -> list[LaunchedNode]:
    """The nodes the launch file starts for the launch arguments ``values``: ``up``'s graph for the
    same words (:func:`up_words`), one process a node.

    Raises:
        ValueError: a launch argument ``up`` refuses (its parser's message), or a bag that exists.
        SchedulingError: an rt_priority outside 0..99.
    """
    from soul_ao.commands.up import add_arguments
    from soul_ao.commands.up_recording import recording_parameters, recording_plan
    from soul_ao.nodes.graph import SINGLE_THREAD_ENV

    parser = argparse.ArgumentParser(prog="ros2 launch soul_ao loop.launch.py", exit_on_error=False)
    add_arguments(parser)
    words = up_words(values)
    try:
        args = parser.parse_args(words)
    except (argparse.ArgumentError, SystemExit) as err:
        raise ValueError(f"launch arguments {' '.join(words)!r}: {err}") from None
    args.rt_priority = rt_priority(args)
    scheduling.check_priority(args.rt_priority)
    recording = recording_plan(args)
    parameters = recording_parameters(recording, args.namespace) if recording is not None else {}
    try:
        observers = int(values.get(OBSERVERS_ARGUMENT) or 0)
    except ValueError:
        raise ValueError(f"launch argument {OBSERVERS_ARGUMENT}:={values[OBSERVERS_ARGUMENT]}: "
                         "a number of subscribers") from None
    graph = loop_graph(args, {}, parameters, observers=observers)
    return [LaunchedNode(executable=node.name, namespace=graph.namespace, parameters=graph.node_parameters(node.name),
                         env=dict(SINGLE_THREAD_ENV)) for node in graph.nodes]
