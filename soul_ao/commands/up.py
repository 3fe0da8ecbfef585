"""``soul-ao up``: the whole loop as four node processes, its state printed while it runs.

Builds (or loads) the calibration first so the nodes start fast, starts ``turbulence_source``,
``wfs_camera``, ``controller`` and ``asm`` (and the recorder with ``--record``), prints frame rate,
residual and SR estimate once a second, and stops every node cleanly on Ctrl-C or SIGTERM (or after
``--frames N``). A node that dies is named, and the others are stopped: nothing is left running.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

from soul_ao.commands.common import add_config_arguments, config_from_args

HELP = "run the loop as ROS 2 nodes (one process each) and show its state; Ctrl-C stops all"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--frames", type=int, default=0, help="stop after N frames (default: run until Ctrl-C)")
    parser.add_argument("--pacing", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep (deterministic, as fast as it can) or realtime (timer at loop.frame_rate_hz)")
    parser.add_argument("--namespace", default="/soul", help="ROS namespace (default /soul)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's)")
    parser.add_argument("--record", action="store_true", help="also start the recorder node")
    parser.add_argument("--period", type=float, default=1.0, help="seconds between status lines (default 1)")


class _Stop(Exception):
    pass


def main(args: argparse.Namespace) -> int:
    from soul_ao.nodes.graph import LOOP_NODES, LoopGraph, LoopMonitor
    from soul_ao.system import SoulSystem

    if args.frames < 0:
        print("soul-ao up: error: --frames must be >= 0", file=sys.stderr)
        return 2
    config = config_from_args(args)
    print(f"calibration (WFS model {config.wfs.model}; cached after the first run)...", file=sys.stderr)
    SoulSystem.build(config)

    def on_signal(signum: int, frame: object) -> None:
        raise _Stop(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    graph = LoopGraph(args.config, args.overrides, namespace=args.namespace, pacing=args.pacing,
                      domain_id=args.domain_id, with_recorder=args.record, max_frames=args.frames)
    monitor = None
    status = 0
    started = time.monotonic()
    try:
        graph.start()
        print(f"started {', '.join(f'{n.name} (pid {n.pid})' for n in graph.nodes)}; "
              f"{args.pacing}, namespace {args.namespace}", file=sys.stderr)
        monitor = LoopMonitor(["strehl"], namespace=args.namespace, domain_id=args.domain_id, keep_values=False)
        last_frame, last_t = None, time.monotonic()
        while True:
            time.sleep(args.period)
            dead = [(n, rc) for n, rc in graph.poll()]
            finished = {n for n, rc in dead if rc == 0}
            if args.frames and finished >= set(LOOP_NODES):       # the recorder is stopped below
                print(f"done: {args.frames} frames in {time.monotonic() - started:.1f} s")
                break
            failed = [(n, rc) for n, rc in dead if rc != 0 or not args.frames]
            if failed:
                for name, rc in failed:
                    print(f"soul-ao up: node {name} DIED (exit code {rc}); last log lines:\n"
                          + "\n".join(graph.log(name).splitlines()[-5:]), file=sys.stderr)
                status = 1
                break
            now = time.monotonic()
            if "strehl" in monitor.last:
                frame, values = monitor.last["strehl"]
                rate = 0.0 if last_frame is None else (frame - last_frame) / (now - last_t)
                last_frame, last_t = frame, now
                diag = monitor.diagnostics
                missed = sum(d.get("missed", 0) for d in diag.values())
                late = sum(d.get("late", 0) for d in diag.values())
                print(f"frame {frame:7d}  {rate:7.0f} frames/s (x{rate / config.loop.frame_rate_hz:.2f} real time)"
                      f"  residual {values[1]:7.1f} nm  SR({config.science.band}) {values[0]:.3f}"
                      f"  missed {missed} late {late}", flush=True)
            else:
                print("waiting for the first frame...", file=sys.stderr)
    except _Stop as stop:
        print(f"soul-ao up: {stop}: stopping the nodes", file=sys.stderr)
    finally:
        if monitor is not None:
            monitor.close()
        codes = graph.stop()
        if args.record:
            report = graph.log("recorder").splitlines()
            start = next((i for i, line in enumerate(report) if "recorded" in line and "published" in line), None)
            if start is not None:
                print("\n".join(report[start:]))
        graph.close()
        for s, handler in old.items():
            signal.signal(s, handler)
        left = [n for n, rc in codes.items() if rc is None]
        if left:
            print(f"soul-ao up: could not stop {', '.join(left)}", file=sys.stderr)
            status = 1
    return status
