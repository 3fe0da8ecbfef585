"""What the recorder writes of the run besides the messages: the run record and its checkpoints.

The recorder runs in the graph with the loop nodes' common parameters (``config_file``,
``overrides``, ``pacing``, ``max_frames``: the graph's parameter file gives them to every node) and
``run_composition`` (which loop nodes share a process, from :class:`~soul_ao.nodes.graph.LoopGraph`).
The configuration recorded is the one the loop nodes declare (asked through their parameter
services, :class:`~soul_ao.nodes.parameter_snapshot.ParameterSnapshot`: the controller's first), else
the recorder's own parameters (a recorder started alone, before the nodes answer).

Every :data:`CHECKPOINT_PERIOD_S` the run record and the per-topic report so far are written as an
MCAP metadata record (:data:`~soul_ao.bag.run_info.CHECKPOINT_RECORD`), at once on disk: a recording
killed by SIGKILL keeps them up to its last checkpoint, and ``soul-ao bag repair`` restores them.
At close they go into ``metadata.yaml`` ``custom_data`` and a final ``soul_ao.run`` record.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any, Callable


from soul_ao.bag.run_info import RUN_KEY, build_run_record, checkpoint_record, dump_run, software_version
from soul_ao.errors import SoulAOError

#: Seconds between two checkpoints.
CHECKPOINT_PERIOD_S = 2.0
#: The common parameters whose values make the run's configuration, in the order the record gives them.
COMMON_PARAMETERS = ("config_file", "overrides", "pacing", "max_frames")
#: Loop nodes asked for the configuration, in this order (the controller holds the profile).
CONFIG_NODES = ("controller", "turbulence_source", "wfs_camera", "asm")


def declare_run_parameters(node: Any) -> dict[str, Any]:
    """Declare the common parameters and ``run_composition`` on the recorder node (read-only); their values."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.parameter import Parameter

    ro = ParameterDescriptor(read_only=True)
    values: dict[str, Any] = {}
    for name, default in (("config_file", ""), ("pacing", "lockstep"), ("max_frames", 0), ("run_composition", "")):
        values[name] = node.declare_parameter(name, default, ro).value
    node.declare_parameter("overrides", Parameter.Type.STRING_ARRAY, ro)  # by type: an empty list has none
    got = node.get_parameter_or("overrides", None)
    values["overrides"] = [str(o) for o in ((got.value if got else None) or []) if o]
    return values


class _NoAnswers:
    """A snapshot with no answer yet (the first record: the recorder's own parameters)."""

    @staticmethod
    def snapshot() -> tuple[int, dict, dict]:
        return 0, {}, {}


class RunCapture:
    """The run record of a recording, built from the nodes' answers, and its checkpoints.

    The record is built (configuration loaded, YAML written) in the snapshot's thread each time a
    node answers; the take loop only writes the ready strings.

    Args:
        node: the recorder's rclpy node (its context and namespace).
        report: returns the recorder's report rows so far.
        report_key: custom_data key of the report.
    """

    def __init__(self, node: Any, report: Callable[[], list[dict[str, Any]]], report_key: str) -> None:
        from soul_ao.nodes.parameter_snapshot import ParameterSnapshot

        self.log = node.get_logger()
        self.own = declare_run_parameters(node)
        self.report, self.report_key = report, report_key
        self._lock = threading.Lock()
        self._run_yaml: str | None = None
        self._built_version = -1
        self._next_checkpoint = 0.0
        self._written_version = -1
        self.checkpoints = 0
        # What a record's first build would import (the system's modules: ~2.5 s) and ask (git), done
        # now, before the recorder subscribes, not in a thread competing with its take loop.
        import soul_ao.system  # noqa: F401
        software_version()
        self._configs: dict[tuple[str, tuple[str, ...]], Any] = {}
        self.snapshot: Any = None
        self.rebuild(_NoAnswers())              # the record of the recorder's own parameters, at once
        self.snapshot = ParameterSnapshot(node.context, node.get_namespace(), exclude=[node.get_fully_qualified_name()],
                                          on_change=self.rebuild)

    def rebuild(self, snapshot: Any = None) -> None:
        """Build the run record from the answers so far of ``snapshot`` (default this one's; the
        configuration: the loop nodes' common parameters, the controller's first, else the recorder's own)."""
        version, parameters, times = (snapshot or self.snapshot).snapshot()
        common, source = dict(self.own), "the recorder's parameters (no loop node answered yet)"
        for name in CONFIG_NODES:
            declared = next((v for node, v in parameters.items() if node.rstrip("/").endswith("/" + name)), None)
            if declared is not None and "config_file" in declared:
                common = {k: declared.get(k, common[k]) for k in COMMON_PARAMETERS}
                source = f"node {name}'s parameters"
                break
        config_file, overrides = str(common["config_file"] or ""), tuple(str(o) for o in common.get("overrides") or [])
        try:
            if (config_file, overrides) not in self._configs:   # loaded once (~20 ms), not per build
                from soul_ao.config import load_config

                self._configs[config_file, overrides] = load_config(config_file or None, list(overrides))
            record = build_run_record(config_file=config_file, overrides=overrides,
                                      config=self._configs[config_file, overrides],
                                      pacing=str(common["pacing"]), max_frames=int(common["max_frames"] or 0),
                                      composition=str(self.own["run_composition"]), parameters=parameters,
                                      parameters_time_ns=times, configuration_source=source)
            text: str | None = dump_run(record)
        except SoulAOError as err:
            self.log.warning(f"no run record in the bag: the run's configuration does not load here ({err})")
            text = None
        with self._lock:
            self._run_yaml, self._built_version = text, version

    def custom_data(self) -> dict[str, str]:
        """custom_data of a checkpoint: the run record (as last built) and the report so far, as JSON
        (YAML reads it; ~100x faster to write than YAML, and this runs in the take loop)."""
        out = {self.report_key: json.dumps(self.report())}
        with self._lock:
            text = self._run_yaml
        if text is not None:
            out[RUN_KEY] = text
        return out

    def tick(self, writer: Any) -> None:
        """Write a checkpoint if one is due, or the record changed since the last (called from the take loop)."""
        now = time.monotonic()
        if now < self._next_checkpoint and self._built_version == self._written_version:
            return
        self._next_checkpoint = now + CHECKPOINT_PERIOD_S
        self._written_version = self._built_version
        name, data = checkpoint_record(self.custom_data())
        writer.write_metadata(name, data)
        self.checkpoints += 1

    def finish(self, writer: Any) -> None:
        """Put the run record into the bag being closed (custom_data, final ``soul_ao.run`` record; the
        recorder puts its report there)."""
        self.snapshot.close()
        self.rebuild()
        with self._lock:
            text = self._run_yaml
        if text is not None:
            writer.custom_data[RUN_KEY] = text
            writer.metadata_records[RUN_KEY] = {"run": text}
