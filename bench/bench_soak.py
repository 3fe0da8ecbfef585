"""Soak benchmark: the real-time graph with the recorder splitting its bag, for ``--minutes`` (issue 17 item 6).

Usage: ``python bench/bench_soak.py --minutes 30 [--rate 250] [--max-bag-size BYTES] [--rt-priority P]
[--set key=value ...]``

Runs the four loop nodes (``--pacing realtime`` at ``--rate`` Hz, the default configuration unless
``--set`` says otherwise) and the recorder with ``--max-bag-size`` (a new .mcap file at that size), the loop nodes SCHED_FIFO at
``--rt-priority`` (20, as ``soul-ao up --pacing realtime``; the recorder 5 below; 0: normal), for
``minutes * 60 * rate`` frames: the nodes stop by themselves at the last frame and publish their final
diagnostics, so every count below is exact. It prints:

- the RSS of every process (``/proc/PID/status`` VmRSS, every ``--sample-s``) at 1 min and at the end,
  and its growth after the first minute (the target: <= 5 %);
- the frames each node processed (its own last diagnostics), the frames of its loop topic the recorder
  recorded, and the difference: frames lost by the recorder (the target: 0); the nodes' missed and
  late frames (real time not held: frames that were never published, not recorder losses);
- for every split file: ``soul-ao bag info`` of the bag and ``pymcap-cli doctor`` of the file.

The calibration cache must be warm (``soul-ao calibrate`` with the same ``--set``), or the nodes pay
for it at start-up. Machine and load: say them with the figures (``uptime`` is printed).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "test"))

#: The loop topic each node publishes once a frame.
OUTPUTS = {"turbulence_source": "turbulence_modes", "wfs_camera": "slopes", "controller": "modal_command",
           "asm": "actuator_positions"}


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def main() -> int:
    from bag_validate import doctor
    from soul_ao.cli import main as cli
    from soul_ao.config import load_config
    from soul_ao.nodes.graph import LOOP_NODES, LoopGraph, LoopMonitor
    from soul_ao.nodes.recorder import REPORT_KEY
    from soul_ao.nodes.ros_env import unique_domain_id

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--rate", type=float, default=250.0, help="loop frame rate [Hz]")
    p.add_argument("--max-bag-size", type=int, default=200 * 1024 * 1024, help="split size [bytes]")
    p.add_argument("--sample-s", type=float, default=10.0, help="seconds between RSS samples")
    p.add_argument("--rt-priority", type=int, default=20, help="SCHED_FIFO priority of the loop nodes (0: normal)")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="configuration key=value")
    p.add_argument("--out", default=None,
                   help="folder for the bag and the node logs, kept (default: a temporary one, removed at the end)")
    args = p.parse_args()
    frames = int(round(args.minutes * 60 * args.rate))
    delay = load_config(None, [f"loop.frame_rate_hz={args.rate:g}", *args.overrides]).loop.delay_frames
    out = Path(args.out or tempfile.mkdtemp(prefix="soul_ao_soak_"))
    bag = out / "bag"
    domain = unique_domain_id(900)
    print(f"soak: {args.minutes:g} min, {frames} frames at {args.rate:g} Hz, split at {args.max_bag_size} bytes, "
          f"bag {bag}; {'SCHED_FIFO ' + str(args.rt_priority) if args.rt_priority else 'normal priority'}; "
          f"{os.cpu_count()} CPUs; {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}",
          flush=True)
    samples: dict[str, list[tuple[float, float]]] = {}
    monitor = LoopMonitor((), namespace="/soul", domain_id=domain, keep_values=False)
    graph = LoopGraph(overrides=[f"loop.frame_rate_hz={args.rate:g}", *args.overrides], pacing="realtime",
                      domain_id=domain, with_recorder=True, max_frames=frames, log_dir=out / "logs",
                      rt_priority=args.rt_priority,
                      node_parameters={"recorder": {"output": str(bag), "max_bag_size": args.max_bag_size}})
    try:
        graph.start()
        t0 = time.monotonic()
        next_sample = t0
        while graph._running(LOOP_NODES) and time.monotonic() - t0 < 60 * args.minutes + 600:
            now = time.monotonic()
            if now >= next_sample:
                next_sample += args.sample_s
                for node in graph.nodes:
                    if (mb := rss_mb(node.pid)) is not None:
                        samples.setdefault(node.name, []).append((now - t0, mb))
            time.sleep(0.2)
        elapsed = time.monotonic() - t0
        loop_codes = {n: rc for n, rc in graph.poll() if n in LOOP_NODES}
        time.sleep(2.0)                      # the last diagnostics and telemetry reach monitor and recorder
        codes = graph.stop(timeout_s=30)
    finally:
        graph.close()
    with monitor._lock:
        diagnostics = {name.rsplit("/", 1)[-1]: dict(d) for name, d in monitor.diagnostics.items()}
    monitor.close()
    print(f"ran {elapsed:.0f} s; exit codes {codes} (loop nodes at their end: {loop_codes})")

    print("\nRSS [MB]        at 1 min   at end   growth")
    for name, series in samples.items():
        first = next((mb for t, mb in series if t >= 60.0), series[0][1])
        last = series[-1][1]
        print(f"  {name:18s} {first:8.1f} {last:8.1f}   {100 * (last - first) / first:+5.1f} %  ({len(series)} samples)")

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    rows = {r["topic"].rsplit("/", 1)[-1]: r for r in yaml.safe_load(meta["custom_data"][REPORT_KEY])}
    print("\nnode               frames  recorded  lost by recorder  missed  late")
    for name, topic in OUTPUTS.items():
        d, r = diagnostics.get(name, {}), rows.get(topic, {})
        done = d.get("frames")
        recorded = (r.get("frames") or 0) - (r.get("repeated") or 0)
        initial = delay if name == "asm" else 0       # the ASM's flat positions of frames 0..delay-1 come first
        lost = None if done is None else done + initial - recorded
        print(f"  {name:16s} {done!s:>7} {recorded:9d} {lost!s:>17} {d.get('missed')!s:>7} {d.get('late')!s:>5}"
              + (f"  (+{initial} initial positions)" if initial else ""))
    print("\nrecorder report (missing: frame-index gaps, lost by the recorder or never published):")
    for name, r in sorted(rows.items()):
        if "frames" in r:
            print(f"  {name:22s} recorded {r['frames']:8d}  first {r['first_frame']:6d}  last {r['last_frame']:8d}"
                  f"  missing {r['missing']}")

    files = sorted(bag.glob("*.mcap"))
    print(f"\nbag: {len(files)} files, {sum(f.stat().st_size for f in files) / 1e6:.0f} MB")
    print(f"  soul-ao bag info: exit code {cli(['bag', 'info', str(bag)])}")
    for f in files:
        summary, errors = doctor(f)
        print(f"  doctor {f.name}: {summary.get('errors')} errors, complete {summary.get('complete')}"
              + (f": {errors[:3]}" if errors else ""))
    if args.out is None:
        shutil.rmtree(out, ignore_errors=True)      # (~14 MB/s at 250 Hz with the default configuration)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
