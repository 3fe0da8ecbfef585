"""Start and stop the loop's node processes as one supervised group.

:class:`LoopGraph` runs each node (``turbulence_source``, ``wfs_camera``, ``controller``, ``asm``, and
``recorder`` when asked) as its own process, ``python -m soul_ao.nodes.<name> --ros-args ...``, with
one parameter file for the common parameters (``config_file``, ``overrides``, ``pacing``,
``max_frames``) and per-node parameters (the recorder's ``run_composition``: which loop nodes share a
process, for the bag's run record), under a namespace (default ``/soul``), in its own ROS domain
if given, with ``OPENBLAS_NUM_THREADS=1`` (4 processes on 2 cores; each node also limits BLAS to one
thread itself, so the same seed gives the same bits however it is started).
Each process gets its own process group and is stopped by it (SIGINT, then SIGTERM, then SIGKILL):
nothing is left running, even when the launcher itself is killed: each node ends with it
(:mod:`soul_ao.nodes.parent_watch`). Output goes to one log file per node.

Faults: in ``lockstep`` a dead node stalls the loop (every stage waits for its inputs) and
:meth:`LoopGraph.poll` names it; :meth:`LoopGraph.restart` starts it again and it rejoins without
restarting the others, thanks to the topics' transient-local history of 100 frames: a restarted
node receives the recent frames, starts at the oldest complete one, and the others ignore what they
have already processed. The restarted node's own state is new (a controller restarts with m = 0, a
WFS with a fresh noise sequence, live parameter changes are lost), so the data after a restart
differs from an uninterrupted run; the turbulence source continues its atmosphere exactly (same seed,
stepped forward). A node dead for more than 100 frames of another node's output cannot rejoin.

A node that ends stuck at start (:data:`soul_ao.nodes.exit_codes.STUCK_AT_START`: no executor turn
within its start cut, its stacks in its log) is started once more by the graph itself, saying so
on stderr: it had done no frame, so nothing is lost.
"""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import yaml

from soul_ao.errors import SoulAOError
from soul_ao.nodes import exit_codes, scheduling
from soul_ao.nodes.pacing import check_pacing
from soul_ao.nodes.parent_watch import launcher_environment
from soul_ao.nodes.ros_env import ros_environment

#: Reader queue of :class:`LoopMonitor` (frames it can fall behind without losing any).
MONITOR_QUEUE_DEPTH = 10000
#: The topics on which the turbulence source counts its audience (``wait_for_subscribers``).
AUDIENCE_TOPICS = ("turbulence_opd", "turbulence_modes")
#: Seconds :class:`LoopMonitor` holds its audience subscriptions for its other readers to match.
MONITOR_MATCH_HOLD_S = 30.0
#: The loop's nodes in the order the light travels; the recorder is added by name.
LOOP_NODES = ("turbulence_source", "wfs_camera", "controller", "asm")
#: Times a process that ended stuck at start (exit_codes.STUCK_AT_START) is started again.
START_RETRIES = 1
#: node name -> module run with ``python -m``.
NODE_MODULES = {name: f"soul_ao.nodes.{name}" for name in (*LOOP_NODES, "recorder", "player", "live_view")}
#: Environment every node process gets on top of ros_environment().
SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class GraphError(SoulAOError):
    """A node of the graph could not start, or died."""


@dataclass
class NodeProcess:
    """One process of the graph (a node, or the composed loop nodes): its name, extra parameters (of
    the ROS node of that name) and, once started, its process."""

    name: str
    module: str
    hosted: tuple[str, ...] = ()    #: the loop nodes a composed process runs (its command-line arguments)
    process: subprocess.Popen | None = None
    log_path: Path | None = None
    restarts: int = 0
    start_retries: int = 0          #: times it was started again after it ended stuck at start
    #: starts the process again (its graph's): a process that ended stuck at start is relaunched
    relaunch: Callable[["NodeProcess"], None] | None = field(default=None, repr=False)

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def returncode(self) -> int | None:
        """None while it runs; its exit code once it ended. One that ended stuck at start is
        relaunched (at most :data:`START_RETRIES` times) and runs again."""
        if self.process is None:
            return None
        code = self.process.poll()
        if code == exit_codes.STUCK_AT_START and self.relaunch is not None and self.start_retries < START_RETRIES:
            self.start_retries += 1
            self.relaunch(self)
            return self.process.poll()
        return code


class LoopGraph:
    """The loop's node processes as a context manager: ``with LoopGraph(...) as graph: ...``.

    Args:
        config_path: YAML file over the built-in default configuration (None = default).
        overrides: ``key=value`` configuration overrides (the nodes' ``overrides`` parameter).
        namespace: ROS namespace of every node and topic.
        pacing: ``lockstep``, ``paced`` or ``realtime`` (:mod:`soul_ao.nodes.pacing`).
        domain_id: ROS_DOMAIN_ID of the processes (None = inherit).
        with_recorder: also start the ``recorder`` node.
        composed: run loop nodes composed (``soul_ao.nodes.composed``, one executor per process)
            instead of one process each: ``True`` = all four in one process, or groups of node
            names, e.g. ``[("turbulence_source", "wfs_camera"), ("controller", "asm")]``; each
            process is named by its nodes joined with ``+`` (restart and kill act on it).
        observers: processes besides the nodes (a :class:`LoopMonitor` subscribed to a turbulence topic)
            that the loop waits for before its first frame.
        extra_ros_args: more ``--ros-args`` arguments given to every node.
        max_frames: the nodes stop after this many frames (0 = run until stopped).
        node_parameters: per-node parameters, ``{"controller": {"gain_scale": 0.5}}``.
        log_dir: where the node logs go (default: a temporary folder removed at stop).
        env: more environment variables for the processes.
        rt_priority: 0 (normal scheduling) or the SCHED_FIFO priority of the loop nodes' processes; the
            recorder runs :data:`soul_ao.nodes.scheduling.RECORDER_BELOW` below it, the live view at
            normal priority (:mod:`soul_ao.nodes.scheduling`; where the OS does not permit it, each
            process says so in its log and runs at normal priority).
        cpus: process (or loop node) name -> the CPUs it is pinned to, e.g. ``{"controller": (1,)}``.
        recorder_composed: with ``with_recorder``, the recorder joins the turbulence source's
            process (:mod:`soul_ao.nodes.composed_recorder`: that process's topics reach the bag
            without DDS, the others through DDS); False: it runs in a process of its own. (The
            source's process, so that the source can tell that every loop topic is recorded before
            frame 0: its own topics from the bus, the others from the recorder's DDS readers.)
        launch_prefix: process name -> the command its command line is run under, e.g.
            ``{"controller": ["ip", "netns", "exec", "soul_b"]}`` (a network namespace: the graph
            across two "hosts" on one machine); the prefix must exec the command (same pid), so
            that the node is stopped by its process group as any other.
    """

    def __init__(self, config_path: str | os.PathLike[str] | None = None, overrides: Sequence[str] = (), *,
                 namespace: str = "/soul", pacing: str = "lockstep", domain_id: int | None = None,
                 rt_priority: int = 0, cpus: dict[str, Sequence[int]] | None = None,
                 recorder_composed: bool = False,
                 with_recorder: bool = False, observers: int = 0, extra_ros_args: Sequence[str] = (), max_frames: int = 0,
                 composed: bool | Sequence[Sequence[str]] = False,
                 node_parameters: dict[str, dict[str, Any]] | None = None,
                 log_dir: str | os.PathLike[str] | None = None, env: dict[str, str] | None = None,
                 launch_prefix: dict[str, Sequence[str]] | None = None) -> None:
        try:
            check_pacing(pacing)
            scheduling.check_priority(rt_priority)
            affinity = {name: scheduling.check_cpus(c) for name, c in (cpus or {}).items()}
        except (ValueError, scheduling.SchedulingError) as err:
            raise GraphError(str(err)) from err
        self.config_path = "" if config_path is None else str(Path(config_path).resolve())
        self.overrides = [str(o) for o in overrides]
        self.namespace = namespace if namespace.startswith("/") else "/" + namespace
        self.pacing = pacing
        self.domain_id = domain_id
        self.extra_ros_args = list(extra_ros_args)
        self.max_frames = int(max_frames)
        self.env = {**ros_environment(domain_id), **SINGLE_THREAD_ENV, **(env or {})}
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self.log_dir = Path(log_dir) if log_dir is not None else None
        parameters = node_parameters or {}
        #: ROS node name -> its parameters (written to the graph's parameter file).
        self.parameters: dict[str, dict[str, Any]] = {n: dict(p) for n, p in parameters.items()}
        groups = [LOOP_NODES] if composed is True else [tuple(g) for g in (composed or [])]
        grouped = [n for g in groups for n in g]
        if sorted(grouped) != sorted(set(grouped)) or not set(grouped) <= set(LOOP_NODES):
            raise GraphError(f"composed: groups of distinct loop nodes ({', '.join(LOOP_NODES)}), got {groups}")
        loop = [NodeProcess("+".join(g), "soul_ao.nodes.composed", tuple(g)) for g in groups] + \
            [NodeProcess(n, NODE_MODULES[n]) for n in LOOP_NODES if n not in grouped]
        self.nodes: list[NodeProcess] = [*loop, *([NodeProcess("recorder", NODE_MODULES["recorder"])]
                                                  if with_recorder and not recorder_composed else [])]
        if with_recorder and recorder_composed:
            self._compose_recorder("turbulence_source")
        # The loop waits for its observers' subscriptions, so they see it from frame 0.
        # (a recorder in the turbulence source's own process reads its topics without a DDS reader)
        recorder_beside_source = with_recorder and "recorder" in self.node("turbulence_source").hosted
        audience = 1 + int(observers) + int(with_recorder and not recorder_beside_source)
        source = self.parameters.setdefault("turbulence_source", {})
        if audience > 1:
            source.setdefault("wait_for_subscribers", audience)
        if with_recorder:                         # and the recorder reads every topic, each node's own too
            for name in LOOP_NODES:               # (a respawned node then loses none of its first frames)
                self.parameters.setdefault(name, {}).setdefault("wait_for_recorder", True)
        self._schedule(int(rt_priority), affinity)
        self._params_file: Path | None = None
        self.launch_prefix = {name: list(prefix) for name, prefix in (launch_prefix or {}).items()}

    def _compose_recorder(self, host: str) -> None:
        """Move the recorder into the process that runs loop node ``host`` (named by its nodes)."""
        process = self.node(host)
        hosted = (*(process.hosted or (process.name,)), "recorder")
        process.name, process.module, process.hosted = "+".join(hosted), "soul_ao.nodes.composed", hosted

    def _schedule(self, rt_priority: int, affinity: dict[str, tuple[int, ...]]) -> None:
        """Write ``rt_priority`` and ``cpus`` into the per-node parameters (a composed process applies
        the highest priority and the union of the CPUs of the nodes it hosts)."""
        hosted_by = {name: n for n in self.nodes for name in (n.hosted or (n.name,))}
        unknown = set(affinity) - {n.name for n in self.nodes} - set(hosted_by)
        if unknown:
            raise GraphError(f"cpus: no process {sorted(unknown)} in this graph "
                             f"(processes: {', '.join(n.name for n in self.nodes)})")
        for name, node in hosted_by.items():
            params = self.parameters.setdefault(name, {})
            if rt_priority:
                below = max(scheduling.priority_range()[0], rt_priority - scheduling.RECORDER_BELOW)
                params.setdefault("rt_priority", below if name == "recorder" else rt_priority)
            cpus = sorted({*affinity.get(name, ()), *affinity.get(node.name, ())})
            if cpus:
                params.setdefault("cpus", scheduling.format_cpus(cpus))

    # --- nodes -----------------------------------------------------------------------------------
    def node(self, name: str) -> NodeProcess:
        """The process named ``name``, or the composed process that runs the node ``name``."""
        for node in self.nodes:
            if node.name == name:
                return node
        for node in self.nodes:
            if name in node.hosted:
                return node
        raise GraphError(f"no node {name!r} in the graph (nodes: {', '.join(n.name for n in self.nodes)})")

    def add_node(self, name: str, module: str | None = None, parameters: dict[str, Any] | None = None) -> NodeProcess:
        """Add a node by name (e.g. ``recorder``) before :meth:`start`."""
        node = NodeProcess(name, module or NODE_MODULES[name])
        self.parameters.setdefault(name, {}).update(parameters or {})
        self.nodes.append(node)
        return node

    @property
    def parameters_file(self) -> Path | None:
        """The parameter file every node is started with (written by :meth:`start`): a node of your
        own started with it takes the graph's configuration."""
        return self._params_file

    def command(self, node: NodeProcess) -> list[str]:
        """The command line that starts ``node``."""
        assert self._params_file is not None
        return [*self.launch_prefix.get(node.name, []), sys.executable, "-m", node.module, *node.hosted,
                "--ros-args", "-r", f"__ns:={self.namespace}",
                "--params-file", str(self._params_file), *self.extra_ros_args]

    def common_parameters(self) -> dict[str, Any]:
        """The parameters every node of the graph gets (``/**`` in the parameter file)."""
        common: dict[str, Any] = {"config_file": self.config_path, "pacing": self.pacing,
                                  "max_frames": self.max_frames}
        if self.overrides:                     # an empty YAML list has no type for rcl: leave it out
            common["overrides"] = self.overrides
        return common

    def parameters_document(self) -> dict[str, Any]:
        """The parameter file's content: the common parameters for ``/**``, then each node's own
        under its full name (which rcl applies over the common ones)."""
        data: dict[str, Any] = {"/**": {"ros__parameters": self.common_parameters()}}
        if any(n.name == "recorder" or "recorder" in n.hosted for n in self.nodes):   # into the bag's run record
            processes = [n.name for n in self.nodes if n.name in LOOP_NODES or n.hosted]
            self.parameters.setdefault("recorder", {}).setdefault("run_composition", ", ".join(processes))
        for name, parameters in self.parameters.items():
            if parameters:
                data[f"{self.namespace}/{name}"] = {"ros__parameters": parameters}
        return data

    def node_parameters(self, name: str) -> dict[str, Any]:
        """Every parameter the parameter file gives the ROS node ``name``: the common ones with its own over them."""
        document = self.parameters_document()
        own = document.get(f"{self.namespace}/{name}", {}).get("ros__parameters", {})
        return {**document["/**"]["ros__parameters"], **own}

    def _write_parameters(self) -> None:
        assert self.log_dir is not None
        self._params_file = self.log_dir / "graph_parameters.yaml"
        from soul_ao.bag.run_info import PlainDumper     # (a list shared by two nodes: no YAML alias)

        self._params_file.write_text(yaml.dump(self.parameters_document(), Dumper=PlainDumper, sort_keys=False))

    def _spawn(self, node: NodeProcess) -> None:
        assert self.log_dir is not None
        node.log_path = self.log_dir / f"{node.name}.log"
        node.relaunch = self._relaunch_stuck
        log = open(node.log_path, "ab")
        try:
            node.process = subprocess.Popen(self.command(node), env={**self.env, **launcher_environment()}, stdout=log,
                                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        finally:
            log.close()

    def start(self) -> "LoopGraph":
        """Start every node (each in its own process group)."""
        unknown = set(self.launch_prefix) - {n.name for n in self.nodes}
        if unknown:
            raise GraphError(f"launch_prefix names no process of the graph: {sorted(unknown)} "
                             f"(processes: {', '.join(n.name for n in self.nodes)})")
        if self.log_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="soul_ao_graph_")
            self.log_dir = Path(self._tmp.name)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._write_parameters()
        try:
            for node in self.nodes:
                self._spawn(node)
        except OSError as err:
            self.stop()
            raise GraphError(f"cannot start node {node.name}: {err}") from err
        return self

    def _relaunch_stuck(self, node: NodeProcess) -> None:
        """Start ``node`` again after it ended stuck at start, and say so (its log keeps the stacks)."""
        stuck_pid = node.pid
        try:
            self._spawn(node)
        except OSError as err:
            print(f"soul_ao: node {node.name} (pid {stuck_pid}) was stuck at start and cannot start again: {err}",
                  file=sys.stderr, flush=True)
            return
        print(f"soul_ao: node {node.name} (pid {stuck_pid}) was {exit_codes.describe(exit_codes.STUCK_AT_START)}: "
              f"started again (pid {node.pid}; log {node.log_path})", file=sys.stderr, flush=True)

    def restart(self, name: str) -> NodeProcess:
        """Start node ``name`` again (after it died or was killed); the others keep running."""
        node = self.node(name)
        if node.returncode() is None and node.process is not None:
            raise GraphError(f"node {name} is still running (pid {node.pid})")
        node.restarts += 1
        self._spawn(node)
        return node

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to node ``name``'s process group (for fault tests) and reap it."""
        node = self.node(name)
        if node.process is None:
            return
        _signal_group(node.process, sig)
        try:
            node.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            _signal_group(node.process, signal.SIGKILL)
            node.process.wait(timeout=10)

    def poll(self) -> list[tuple[str, int]]:
        """The nodes that have exited, as (name, return code)."""
        return [(n.name, rc) for n in self.nodes if (rc := n.returncode()) is not None]

    def finished_runs(self) -> bool:
        """Whether every node has exited having finished its run (:data:`exit_codes.FINISHED_CODES`:
        a teardown that hung and was cut counts, and :meth:`report` names it)."""
        return all(n.returncode() in exit_codes.FINISHED_CODES for n in self.nodes)

    def running(self) -> list[str]:
        return [n.name for n in self.nodes if n.process is not None and n.returncode() is None]

    def wait(self, timeout_s: float, nodes: Sequence[str] | None = None) -> bool:
        """Wait until every node (or every one of ``nodes``, e.g. ``LOOP_NODES``: the recorder runs until
        stopped) has exited (max_frames runs); True if they all did in time."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self._running(nodes):
                return True
            time.sleep(0.05)
        return not self._running(nodes)

    def _running(self, nodes: Sequence[str] | None) -> list[str]:
        """The running processes among ``nodes`` (all if None); a composed process counts for the nodes it hosts."""
        return [n.name for n in self.nodes if n.process is not None and n.returncode() is None
                and (nodes is None or n.name in nodes or set(n.hosted) & set(nodes))]

    def log(self, name: str) -> str:
        node = self.node(name)
        if node.log_path is None or not node.log_path.exists():
            return ""
        return node.log_path.read_text(errors="replace")

    def report(self, tail_lines: int = 60) -> str:
        """Each node's state (running, or its exit code) and, for every node that did not exit with
        0, the last ``tail_lines`` of its log: what a failing test prints, so that a traceback (an
        exception, or the exit watchdog's dump) is read in full rather than cut by pytest."""
        parts = []
        for n in self.nodes:
            rc = n.returncode()
            parts.append(f"--- {n.name}: {'running' if rc is None else exit_codes.describe(rc)}")
            if rc != exit_codes.FINISHED:
                parts.extend(self.log(n.name).splitlines()[-tail_lines:])
        return "\n".join(parts)

    def stop(self, timeout_s: float = 5.0) -> dict[str, int | None]:
        """Stop every node: SIGINT, then SIGTERM, then SIGKILL; return the exit codes.

        The loop nodes go first, the other nodes (recorder) after them: a loop node publishes its
        last telemetry batch when it stops, and the recorder must still be there to take it.
        """
        loop = [n for n in self.nodes if n.name in LOOP_NODES or n.hosted]
        for group in (loop, [n for n in self.nodes if n not in loop]):
            self._stop_group(group, timeout_s)
        for n in self.nodes:                     # anything left in a node's group (children)
            if n.process is not None:
                _signal_group(n.process, signal.SIGKILL)
        codes = {n.name: n.returncode() for n in self.nodes}
        return codes

    @staticmethod
    def _stop_group(nodes: list[NodeProcess], timeout_s: float) -> None:
        for sig, wait_s in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 2.0), (signal.SIGKILL, 5.0)):
            alive = [n for n in nodes if n.process is not None and n.process.poll() is None]
            if not alive:
                break
            for n in alive:
                _signal_group(n.process, sig)
            deadline = time.monotonic() + wait_s
            for n in alive:
                try:
                    n.process.wait(timeout=max(deadline - time.monotonic(), 0.01))
                except subprocess.TimeoutExpired:
                    pass

    def close(self) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> "LoopGraph":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _signal_group(process: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(process.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class LoopMonitor:
    """Watch the graph's topics from this process: values, publish timestamps, events, diagnostics.

    Runs its own rclpy context and executor in a background thread (the single-threaded executor,
    which, unlike Kilted's EventsExecutor, delivers each message's rmw info: publish and receive
    timestamps). A telemetry batch is split into its frames, each with the batch's timestamps. Used by ``soul-ao up`` (loop state), the tests (recorded topics) and the benchmark
    (per-hop latency from the publish timestamps of one frame on successive topics).

    A monitor that is one of the loop's observers (``LoopGraph(observers=...)``) must see every
    topic from frame 0, but the source counts its audience on the turbulence topics only
    (:data:`AUDIENCE_TOPICS`), and DDS matches each reader with each writer on its own schedule: a
    reader of ``actuator_positions`` matched after 100 frames (a busy machine, a fast loop) would
    miss the first ones. So the monitor subscribes to an audience topic only once each of its
    other readers has matched a writer (or after :data:`MONITOR_MATCH_HOLD_S`).

    Args:
        topics: array topics to subscribe to (relative to ``namespace``).
        namespace: the graph's namespace.
        domain_id: ROS_DOMAIN_ID (None = this process's).
        keep_values: store every message's array (tests); else only timestamps and the last value.
    """

    def __init__(self, topics: Sequence[str], *, namespace: str = "/soul", domain_id: int | None = None,
                 keep_values: bool = True) -> None:
        import threading

        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Float32MultiArray, String

        from soul_ao.nodes.base import DIAGNOSTICS_TOPIC, EVENTS_QOS, EVENTS_TOPIC, LOOP_QOS
        from soul_ao.frame_messages import parse_frames

        self.namespace = namespace.rstrip("/")
        self.values: dict[str, dict[int, Any]] = {t: {} for t in topics}
        self.stamps: dict[str, dict[int, tuple[int, int]]] = {t: {} for t in topics}
        self.last: dict[str, tuple[int, Any]] = {}
        self.events: list[dict[str, Any]] = []
        self.diagnostics: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        from rclpy.signals import SignalHandlerOptions
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, args=[],
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("soul_ao_monitor", context=self.context, namespace=self.namespace or "/",
                                      start_parameter_services=False)
        import json

        def array_callback(topic: str) -> Any:
            def callback(msg: Any, info: Any) -> None:
                try:
                    first, batch = parse_frames(msg, topic=topic)
                except SoulAOError:
                    return
                stamp = (int(info["source_timestamp"]), int(info["received_timestamp"]))
                with self._lock:
                    for frame, values in enumerate(batch, start=first):     # a telemetry batch: each frame
                        self.stamps[topic][frame] = stamp
                        kept = values.copy()
                        if keep_values:
                            self.values[topic][frame] = kept
                        self.last[topic] = (frame, kept)
            return callback

        # A deep reader queue: an observer that falls behind (a busy machine) must not lose frames.
        monitor_qos = copy.copy(LOOP_QOS)
        monitor_qos.depth = MONITOR_QUEUE_DEPTH

        def subscribe(topic: str) -> Any:
            return self.node.create_subscription(Float32MultiArray, f"{self.namespace}/{topic}",
                                                 array_callback(topic), monitor_qos)

        held = [t for t in topics if t in AUDIENCE_TOPICS]
        others = [subscribe(t) for t in topics if t not in AUDIENCE_TOPICS]
        if held and others:                     # the loop starts once we read an audience topic
            hold_until = time.monotonic() + MONITOR_MATCH_HOLD_S

            def release_audience() -> None:
                if hold_timer.is_canceled():
                    return
                if all(s.get_publisher_count() > 0 for s in others) or time.monotonic() > hold_until:
                    hold_timer.cancel()
                    for topic in held:
                        subscribe(topic)
            hold_timer = self.node.create_timer(0.02, release_audience)
        else:
            for topic in held:
                subscribe(topic)

        def on_event(msg: Any) -> None:
            with self._lock:
                self.events.append(json.loads(msg.data))

        def on_diag(msg: Any) -> None:
            data = json.loads(msg.data)
            with self._lock:
                self.diagnostics[data["node"]] = data

        self.node.create_subscription(String, f"{self.namespace}/{EVENTS_TOPIC}", on_event, EVENTS_QOS)
        self.node.create_subscription(String, f"{self.namespace}/{DIAGNOSTICS_TOPIC}", on_diag, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception:  # noqa: BLE001 - shutdown races end the thread
            pass

    def count(self, topic: str) -> int:
        with self._lock:
            return len(self.stamps[topic])

    def publish_times(self, topic: str) -> dict[int, int]:
        """Each frame of ``topic`` seen so far and when its publisher sent it (DDS source timestamp,
        ns of the system clock); a frame published again keeps its latest time."""
        with self._lock:
            return {frame: sent for frame, (sent, _) in self.stamps[topic].items()}

    def wait_for(self, topic: str, n_frames: int, timeout_s: float) -> bool:
        """Wait until ``n_frames`` frames of ``topic`` were seen."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.count(topic) >= n_frames:
                return True
            time.sleep(0.02)
        return self.count(topic) >= n_frames

    def array(self, topic: str, frames: Sequence[int]) -> Any:
        import numpy as np
        with self._lock:
            return np.stack([self.values[topic][k] for k in frames])

    def close(self) -> None:
        try:
            self.context.try_shutdown()
        finally:
            self._thread.join(timeout=2)
            self.executor.shutdown()
            self.node.destroy_node()

    def __enter__(self) -> "LoopMonitor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
