"""What the bag's run record costs the recorder: the record's build (in the parameter-snapshot thread) and a
checkpoint (in the take loop: report as JSON, metadata record written), for SOUL's default configuration.

The four loop nodes' parameters are what they declare at the start (500 gains and forgetting factors
on the controller); the report has the graph's 17 topics. The take loop's budget is its 5 ms round
(and a 16-deep publisher at 1 kHz gives it 16 ms): a checkpoint every 2 s must stay far below.

Usage: ``python bench/bench_run_record.py [--repeat 20]``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    import json
    import os

    from soul_ao.bag.run_info import build_run_record, checkpoint_record, dump_run
    from soul_ao.bag.writer import BagWriter
    from soul_ao.config import load_config

    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args()
    config = load_config()
    n = config.controller.n_controlled
    common = {"config_file": "", "overrides": [], "pacing": "realtime", "max_frames": 0}
    parameters = {"/soul/turbulence_source": {**common, "seeing_arcsec": 0.8, "wind_speed_m_s": [2.0, 4, 6, 25]},
                  "/soul/wfs_camera": {**common, "magnitude_r": 9.0, "read_noise_e": 0.5},
                  "/soul/controller": {**common, "gain": [0.4] * n, "forgetting_factor": [1.0] * n, "profile": "x"},
                  "/soul/asm": {**common, "force_limit_n": 1.0, "stroke_limit_nm": 30000.0}}
    rows = [{"topic": f"/soul/topic_{i}", "type": "std_msgs/msg/Float32MultiArray", "recorded": 10000, "bytes": 1 << 30,
             "first_frame": 0, "last_frame": 9999, "every": 1, "frames": 10000, "published": 10000, "missing": 0,
             "repeated": 0, "out_of_order": 0, "not_published": 0, "lost": 0} for i in range(17)]
    build_run_record(config_file="", overrides=[], pacing="realtime", parameters=parameters)   # imports, git: once
    t0 = time.perf_counter()
    for _ in range(args.repeat):
        text = dump_run(build_run_record(config_file="", overrides=[], pacing="realtime", parameters=parameters))
    build_ms = (time.perf_counter() - t0) / args.repeat * 1e3
    with tempfile.TemporaryDirectory() as tmp:
        writer = BagWriter(Path(tmp) / "bag")
        t0 = time.perf_counter()
        for _ in range(args.repeat):
            name, data = checkpoint_record({"soul_ao.recorder.report": json.dumps(rows), "soul_ao.run": text})
            writer.write_metadata(name, data)
        checkpoint_ms = (time.perf_counter() - t0) / args.repeat * 1e3
        writer.close()
    print(f"machine: {platform.node()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"run record ({len(text) / 1024:.0f} KB of YAML): built in {build_ms:.1f} ms (snapshot thread)")
    print(f"checkpoint (report of {len(rows)} topics + record, one metadata record): {checkpoint_ms:.2f} ms "
          f"(take loop, every 2 s)")


if __name__ == "__main__":
    main()
