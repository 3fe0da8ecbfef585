"""``soul-ao up --record``'s options: where the bag goes, what it holds, what it costs.

``-o BAG`` (implies ``--record``), ``--include RE`` / ``--exclude RE`` (the recorder's filters; the
turbulence source then waits before frame 0 for readers of the recorded topics only) and
``--compression zstd``; before the run, the bag's path and its size per frame and per second
(:mod:`soul_ao.bag.budget`); after it, the path and the size on disk.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any


def add_recording_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", metavar="BAG",
                        help="the bag directory to create (implies --record; default bags/soul_<time>)")
    parser.add_argument("--include", metavar="RE", default="",
                        help="with --record: record only the topics matching RE (re.search on the full name)")
    parser.add_argument("--exclude", metavar="RE", default="",
                        help="with --record: leave out the topics matching RE, e.g. turbulence_opd (46 %% of a "
                             "bag at the SOUL scale, ~56 kB a frame in all)")
    parser.add_argument("--compression", choices=("none", "zstd"), default="none",
                        help="with --record: MCAP chunk compression; zstd saves ~19 %% of a SOUL-scale bag (the "
                             "images ~30 %%, the other arrays 8-10 %%) for ~1 s of a core per 95 MB: worth it "
                             "in lock-step, at a cost in real time")


def recording_plan(args: argparse.Namespace) -> dict[str, str] | None:
    """The recorder's settings from ``--record``, ``-o``, ``--include``, ``--exclude``, ``--compression``
    (None: no recording); ValueError names a bad option. ``-o`` implies ``--record``."""
    from soul_ao.nodes.recorder import default_output

    if args.output:
        args.record = True
    if not args.record:
        given = [f"--{k}" for k in ("include", "exclude") if getattr(args, k)] + \
            (["--compression"] if args.compression != "none" else [])
        if given:
            raise ValueError(f"{', '.join(given)}: only with --record (or -o BAG)")
        return None
    for key in ("include", "exclude"):
        try:
            re.compile(getattr(args, key))
        except re.error as err:
            raise ValueError(f"--{key} {getattr(args, key)!r}: not a regular expression ({err})") from err
    output = args.output or default_output()
    if Path(output).exists():
        raise ValueError(f"bag {output} already exists; refusing to overwrite it")
    return {"output": output, "include": args.include, "exclude": args.exclude, "compression": args.compression}


def recording_parameters(recording: dict[str, str], namespace: str) -> dict[str, dict[str, Any]]:
    """Node parameters of a recording: the recorder's settings, and the loop topics it records, which
    the loop nodes wait for the recorder to read before their first frame (``wait_for_recorder``:
    all by default; none: they wait for nothing)."""
    from soul_ao.bag.budget import selected
    from soul_ao.nodes.base import IMAGE_TOPICS, RECORDED_TOPICS
    from soul_ao.nodes.graph import LOOP_NODES

    recorder = {"output": str(Path(recording["output"]).resolve())}
    recorder.update({k: recording[k] for k in ("include", "exclude") if recording[k]})
    if recording["compression"] != "none":
        recorder["compression"] = recording["compression"]
    parameters: dict[str, dict[str, Any]] = {"recorder": recorder}
    if recording["include"] or recording["exclude"]:
        topics = list(selected(dict.fromkeys((*RECORDED_TOPICS, *IMAGE_TOPICS), 0.0), namespace,
                               recording["include"], recording["exclude"]))
        for node in LOOP_NODES:
            parameters[node] = {"recorded_topics": list(topics)} if topics else {"wait_for_recorder": False}
    return parameters


def recording_size(system: Any, recording: dict[str, str], namespace: str) -> str:
    """What the recording will cost on disk, in words, with what to do about it."""
    from soul_ao.bag.budget import describe, selected, topic_bytes_per_frame

    topics = selected(topic_bytes_per_frame(system), namespace, recording["include"], recording["exclude"])
    hint = "" if (recording["include"] or recording["exclude"]) else " (--exclude RE records less)"
    return describe(topics, system.config.loop.frame_rate_hz) + hint


def bag_line(output: str) -> str:
    """``bag: bags/soul_... (123.4 MB)``, or that no bag was written."""
    path = Path(output)
    if not path.is_dir():
        return f"bag: none written at {output} (see the recorder's lines above)"
    size = sum(f.stat().st_size for f in path.iterdir() if f.is_file())
    return f"bag: {output} ({size / 1e6:.1f} MB)"
