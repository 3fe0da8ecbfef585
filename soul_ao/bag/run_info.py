"""What run a bag holds: the run's configuration and every node's parameters at the start, in the bag.

The recorder writes a *run record* (:func:`build_run_record`): the merged configuration (the built-in
YAML, the run's ``config_file`` and ``overrides`` applied), the configuration file and overrides as
given, the controller's profile, the pacing, the composition (which loop nodes share a process), the
calibration identity (the cache keys and files of the KL basis and interaction matrix the nodes load),
the seed, the software version, and the parameters each node of the graph declared, asked of it
through its parameter services once it is seen (:mod:`soul_ao.nodes.parameter_snapshot`), so that
no node is missed as ``/parameter_events`` misses those that declared before the recorder subscribed.

Where it is stored, readable by any MCAP or rosbag2 reader:

- ``metadata.yaml`` ``custom_data`` key :data:`RUN_KEY` (a YAML string);
- an MCAP metadata record :data:`RUN_KEY` (key ``run``, the same YAML) at the end of each file;
- a metadata record :data:`CHECKPOINT_RECORD` written every few seconds during the run, holding the
  run record and the recorder's report so far (keys: the ``custom_data`` keys, and
  :data:`CHECKPOINT_KEY` with the checkpoint's time): ``soul-ao bag repair`` of a killed recording
  restores both from the last checkpoint.

:func:`analysis_config` gives the configuration an analysis uses: the bag's, with ``--config`` and
``--set`` over it (and a note naming each value they change); a bag without a run record (older
versions) gets the configuration given, as before, and the note says the bag records none.
"""

from __future__ import annotations

import functools
import os
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from soul_ao.errors import BagError, ConfigError

#: custom_data key and MCAP metadata record name of the run record.
RUN_KEY = "soul_ao.run"
#: Name of the MCAP metadata records written during the run (run record and report so far).
CHECKPOINT_RECORD = "soul_ao.checkpoint"
#: Key of a checkpoint record (and of the custom_data a repair restores from it): when it was written.
CHECKPOINT_KEY = "soul_ao.checkpoint"
#: Format version of the run record.
RUN_FORMAT = 1


@functools.lru_cache(maxsize=1)
def _software_version() -> tuple[tuple[str, str], ...]:
    return tuple(_ask_software_version().items())


def software_version() -> dict[str, str]:
    """soul_ao's version and, in a git checkout, its commit (``+dirty`` when the tree has changes); asked once."""
    return dict(_software_version())


def _ask_software_version() -> dict[str, str]:
    import soul_ao

    out = {"soul_ao": soul_ao.__version__}
    here = Path(soul_ao.__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=5).stdout.strip()
        if commit:
            dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            out["git_commit"] = commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def calibration_identity(config: Any) -> dict[str, str]:
    """The calibration-cache entries (``<name>-<key>.npz``) the run's nodes load, from the configuration alone."""
    from soul_ao.physics.calibration import CalibrationCache
    from soul_ao.system import basis_description, interaction_description

    cache = CalibrationCache(config.calibration.cache_dir or None)
    out = {"cache_dir": str(cache.directory)}
    for name, description in (("kl_basis", basis_description(config)),
                              ("interaction", interaction_description(config))):
        out[name] = cache.path(name, CalibrationCache.key(description)).name
    return out


def build_run_record(*, config_file: str, overrides: Sequence[str], pacing: str, max_frames: int = 0,
                     composition: str = "", config: Any = None, parameters: Mapping[str, Mapping[str, Any]] | None = None,
                     parameters_time_ns: Mapping[str, int] | None = None,
                     configuration_source: str = "") -> dict[str, Any]:
    """The run record (see the module docstring) of a run started with these common parameters
    (``config``: the run's configuration when the caller has it, else loaded from them).

    Raises:
        ConfigError: the configuration does not load (the nodes would have refused it too).
    """
    from soul_ao.config import load_config

    overrides = [str(o) for o in overrides if o]
    if config is None:
        config = load_config(config_file or None, overrides)
    return {
        "format": RUN_FORMAT,
        "configuration_source": configuration_source,
        "config_file": config_file,
        "overrides": overrides,
        "pacing": pacing,
        "max_frames": int(max_frames),
        "composition": composition or "one process per node",
        "seed": config.seed,
        "profile": config.controller.profile,
        "calibration": calibration_identity(config),
        "software": software_version(),
        "configuration": config.to_dict(),
        "parameters": {node: dict(values) for node, values in (parameters or {}).items()},
        "parameters_time_ns": {node: int(t) for node, t in (parameters_time_ns or {}).items()},
    }


def dump_run(record: Mapping[str, Any]) -> str:
    """The run record as the YAML string stored in the bag (no anchors: each value written out)."""
    return yaml.dump(dict(record), Dumper=PlainDumper, sort_keys=False, default_flow_style=None, width=1 << 16)


class PlainDumper(getattr(yaml, "CSafeDumper", yaml.SafeDumper)):  # type: ignore[misc]  # libyaml: ~3x faster
    """A safe dumper that writes a value shared by several keys in full each time (no ``&id001``:
    rcl's parameter-file parser refuses aliases, "Will not support aliasing")."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


@dataclass
class RunRecord:
    """A run record read from a bag."""

    configuration: dict[str, Any]
    config_file: str = ""
    overrides: list[str] = field(default_factory=list)
    pacing: str = ""
    max_frames: int = 0
    composition: str = ""
    seed: int | None = None
    profile: str = ""
    calibration: dict[str, str] = field(default_factory=dict)
    software: dict[str, str] = field(default_factory=dict)
    parameters: dict[str, dict[str, Any]] = field(default_factory=dict)
    parameters_time_ns: dict[str, int] = field(default_factory=dict)
    configuration_source: str = ""
    checkpoint: str = ""            #: set when read from a checkpoint (a killed recording's, repaired)

    @classmethod
    def from_yaml(cls, text: str, where: str) -> "RunRecord":
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise BagError(f"{where}: run record {RUN_KEY} is not valid YAML ({err})") from err
        if not isinstance(data, dict) or not isinstance(data.get("configuration"), dict):
            raise BagError(f"{where}: run record {RUN_KEY} holds no configuration mapping")
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in data.items() if k in known})

    def config(self) -> Any:
        """The run's configuration as a :class:`~soul_ao.config.SoulConfig` (validated)."""
        from soul_ao.config import load_config

        return load_config(None, [self.configuration])

    def describe(self) -> list[str]:
        """What ``bag info`` prints of the run."""
        c = self.configuration
        loop, atm = c.get("loop", {}), c.get("atmosphere", {})
        lines = [f"configuration file {self.config_file or 'built-in'}, overrides {' '.join(self.overrides) or 'none'}"
                 + (f" (from {self.configuration_source})" if self.configuration_source else ""),
                 f"pacing {self.pacing}, composition {self.composition}, max frames {self.max_frames or 'none'}",
                 f"loop {loop.get('frame_rate_hz')} Hz, delay {loop.get('delay_frames')} frames; profile "
                 f"{self.profile}; seeing {atm.get('seeing_arcsec')}\"; magnitude "
                 f"{c.get('guide_star', {}).get('magnitude_r')}; band {c.get('science', {}).get('band')}; "
                 f"force limit {c.get('asm', {}).get('force_limit_n')} N; WFS {c.get('wfs', {}).get('model')}",
                 f"seed {self.seed}; calibration {', '.join(f'{k} {v}' for k, v in self.calibration.items())}",
                 f"software {', '.join(f'{k} {v}' for k, v in self.software.items())}",
                 f"parameters at the start of {len(self.parameters)} node(s): "
                 + (", ".join(f"{n} ({len(v)})" for n, v in sorted(self.parameters.items())) or "none")]
        if self.checkpoint:
            lines.append(f"(restored from the recorder's last checkpoint, {self.checkpoint})")
        return lines


def _custom_data(bag: Path) -> dict[str, str]:
    path = bag / "metadata.yaml"
    if not path.is_file():
        return {}
    try:
        info = (yaml.safe_load(path.read_text(encoding="utf-8")) or {}).get("rosbag2_bagfile_information") or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError, AttributeError):
        return {}
    custom = info.get("custom_data") if isinstance(info, dict) else None
    return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}


def _mcap_run_yaml(bag: Path) -> str | None:
    """The last run record in the bag's MCAP files (a bag without metadata.yaml), or None."""
    from mcap.reader import make_reader

    text = None
    for path in sorted(bag.glob("*.mcap")):
        try:
            with open(path, "rb") as stream:
                for record in make_reader(stream).iter_metadata():
                    if record.name == RUN_KEY and "run" in record.metadata:
                        text = record.metadata["run"]
                    elif record.name == CHECKPOINT_RECORD and RUN_KEY in record.metadata:
                        text = record.metadata[RUN_KEY]
        except Exception:  # noqa: BLE001 - an unfinished or damaged file: what was read stands
            continue
    return text


def read_run(bag: str | os.PathLike[str]) -> RunRecord | None:
    """The bag's run record, or None for a bag that holds none (recorded by an older version).

    Raises:
        BagError: a run record is there but unreadable.
    """
    bag = Path(bag)
    custom = _custom_data(bag)
    text = custom.get(RUN_KEY)
    where = f"bag {bag} (metadata.yaml)"
    if text is None and bag.is_dir():
        text, where = _mcap_run_yaml(bag), f"bag {bag} (MCAP metadata)"
    if text is None:
        return None
    record = RunRecord.from_yaml(text, where)
    record.checkpoint = custom.get(CHECKPOINT_KEY, "")
    return record


def _flat(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def changed_keys(before: Any, after: Any) -> list[tuple[str, Any, Any]]:
    """(dotted key, value before, value after) of each configuration value that differs."""
    a, b = _flat(before.to_dict()), _flat(after.to_dict())
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass
class AnalysisConfig:
    """The configuration an analysis uses, and where it came from."""

    config: Any
    note: str
    run: RunRecord | None
    overridden: set[str] = field(default_factory=set)      #: dotted keys --config/--set changed


def analysis_config(bag: str | os.PathLike[str], config_path: str | None, overrides: Sequence[str],
                    *, fallback: Any = None, fallback_note: str = "") -> AnalysisConfig:
    """The bag's configuration with ``config_path`` and ``overrides`` (``--config``/``--set``) over it.

    Without a run record in the bag: ``fallback`` (the caller's older way, e.g. the configuration
    given) with ``fallback_note``, or the configuration given, with a note that the bag records none.

    Raises:
        ConfigError: the recorded configuration, the file or an override does not load.
        BagError: the run record is unreadable.
    """
    from soul_ao.config import _read_yaml, load_config

    run = read_run(bag)
    if run is None:
        config = fallback if fallback is not None else load_config(config_path, overrides)
        note = fallback_note or ("the configuration given (--config/--set, else the built-in one): the bag "
                                 "records none (recorded by an older soul_ao)")
        return AnalysisConfig(config, note, None)
    try:
        recorded = run.config()
    except ConfigError as err:
        raise ConfigError(f"bag {bag}: its recorded configuration does not load in this soul_ao ({err}); "
                          "analyse it with the soul_ao that recorded it, or give --config") from err
    given = [*([_read_yaml(Path(config_path))] if config_path else []), *overrides]
    config = load_config(None, [run.configuration, *given]) if given else recorded
    changes = changed_keys(recorded, config)
    note = "the run's, recorded in the bag"
    if given:
        what = " ".join([*([f"--config {config_path}"] if config_path else []), *(f"--set {o}" for o in overrides)])
        note += (f"; {what} over it changes " + ", ".join(f"{k} {_short(a)} -> {_short(b)}" for k, a, b in changes)
                 if changes else f"; {what} changes nothing of it")
    return AnalysisConfig(config, note, run, {k for k, _, _ in changes})


def checkpoint_record(custom_data: Mapping[str, str]) -> tuple[str, dict[str, str]]:
    """The MCAP metadata record of a checkpoint: the custom_data so far and the time it was written."""
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    return CHECKPOINT_RECORD, {**{str(k): str(v) for k, v in custom_data.items()},
                               CHECKPOINT_KEY: f"{stamp} ({time.time_ns()} ns)"}
