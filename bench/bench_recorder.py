"""Recorder throughput (messages/s, MB/s) and loss at the loop rate, for the graph's full set of topics.

Publishers emulate the node graph: one process per producer node, the graph's topics and sizes
(turbulence_opd 80x80, turbulence_modes 600, slopes 2x1200, residual_modes 600, strehl 2,
modal_measurement / modal_command 500, actuator_commands / positions / forces 672, mirror_opd 80x80;
``--pyramid`` adds wfs_frame 120x120), published by a timer at the loop rate (frame-convention
Float32MultiArray, reliable, transient-local depth 16, as the graph's LOOP_QOS). The recorder runs
as its own process (``python -m soul_ao.nodes.recorder``) and reports recorded vs published (frame
index) per topic.

Usage: ``python bench/bench_recorder.py [--rate 1000] [--seconds 10] [--pyramid] [--compression zstd]``.
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

NODES = {
    "turbulence_source": {"turbulence_opd": ((80, 80), ("rows", "columns")), "turbulence_modes": ((600,), ("modes",))},
    "wfs_camera": {"slopes": ((2400,), ("slopes",)), "residual_modes": ((600,), ("modes",)), "strehl": ((2,), ("values",))},
    "controller": {"modal_measurement": ((500,), ("modes",)), "modal_command": ((500,), ("modes",)),
                   "actuator_commands": ((672,), ("actuators",))},
    "asm": {"actuator_positions": ((672,), ("actuators",)), "actuator_forces": ((672,), ("actuators",)),
            "mirror_opd": ((80, 80), ("rows", "columns"))},
}

PUBLISHER = textwrap.dedent(
    """
    import sys, time, numpy as np, rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, DurabilityPolicy
    from rclpy.task import Future
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import Float32MultiArray
    from soul_ao.frame_messages import make_array_message
    name, n_frames, rate, specs = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), eval(sys.argv[4])
    rclpy.init()
    node = Node('fake_' + name, namespace='/soul')
    qos = QoSProfile(depth=16, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {t: node.create_publisher(Float32MultiArray, t, qos) for t in specs}
    while any(p.get_subscription_count() < 1 for p in pubs.values()):
        time.sleep(0.02)
    rng = np.random.default_rng(0)
    data = {t: rng.normal(0, 1, shape).astype(np.float32) for t, (shape, _) in specs.items()}
    done, k = Future(), [0]
    late = [0]
    t0 = time.monotonic()
    def tick():
        if k[0] >= n_frames:
            if not done.done():
                done.set_result(True)
            return
        for t, (shape, labels) in specs.items():
            pubs[t].publish(make_array_message(k[0], data[t], labels))
        k[0] += 1
    ex = EventsExecutor(); ex.add_node(node)
    timer = node.create_timer(1.0 / rate, tick)
    ex.spin_until_future_complete(done, timeout_sec=3600.0)
    elapsed = time.monotonic() - t0
    print(f'{name}: published {k[0]} frames in {elapsed:.2f} s ({k[0] / elapsed:.0f} frames/s)', flush=True)
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        ex.spin_until_future_complete(Future(), timeout_sec=0.1)
    ex.shutdown(); node.destroy_node(); rclpy.try_shutdown()
    """
)


def main() -> int:
    from soul_ao.nodes.ros_env import ros_environment, unique_domain_id

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz]")
    ap.add_argument("--seconds", type=float, default=10.0, help="publishing time [s]")
    ap.add_argument("--pyramid", action="store_true", help="add wfs_frame 120x120 (pyramid WFS model)")
    ap.add_argument("--compression", default="none", choices=("none", "zstd"))
    ap.add_argument("--out", help="bag directory (default: a temporary one, deleted)")
    args = ap.parse_args()
    nodes = {k: dict(v) for k, v in NODES.items()}
    if args.pyramid:
        nodes["wfs_camera"]["wfs_frame"] = ((120, 120), ("rows", "columns"))
    n_frames = int(args.rate * args.seconds)
    env = ros_environment(unique_domain_id(57))
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["OPENBLAS_NUM_THREADS"] = "1"
    tmp = tempfile.TemporaryDirectory(prefix="bench_recorder_")
    bag = Path(args.out) if args.out else Path(tmp.name) / "bench"
    procs: list[subprocess.Popen] = []
    try:
        rec = subprocess.Popen([sys.executable, "-m", "soul_ao.nodes.recorder", "-o", str(bag), "--compression",
                                args.compression], env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, start_new_session=True)
        procs.append(rec)
        time.sleep(2.0)
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        for name, specs in nodes.items():
            procs.append(subprocess.Popen([sys.executable, "-c", PUBLISHER, name, str(n_frames), str(args.rate), repr(specs)],
                                          env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                          start_new_session=True))
        t_start = time.monotonic()
        for p in procs[1:]:
            out, err = p.communicate(timeout=args.seconds * 10 + 60)
            print(out.strip() or err.strip()[-500:])
        t_pub = time.monotonic() - t_start
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)
        out, err = rec.communicate(timeout=60)
        if rec.returncode != 0:
            print(err[-2000:])
            return 1
        lines = [ln for ln in out.splitlines() if ln.startswith("/soul/")]
        recorded = sum(int(ln.split()[1]) for ln in lines)
        published = sum(int(ln.split()[2]) for ln in lines if ln.split()[2].isdigit())
        missing = sum(int(ln.split()[3]) for ln in lines if ln.split()[3].isdigit())
        size = sum(f.stat().st_size for f in bag.glob("*.mcap"))
        topics = len(lines)
        print("\n".join(lines))
        print(f"\nrecorder at {args.rate:g} Hz, {topics} topics, {args.seconds:g} s ({t_pub:.1f} s wall incl. start-up), "
              f"compression {args.compression}:")
        print(f"  recorded {recorded} of {published} published messages, {missing} missing "
              f"({100.0 * missing / max(published, 1):.3f} % loss)")
        print(f"  throughput {recorded / args.seconds:.0f} messages/s, {size / args.seconds / 1e6:.1f} MB/s "
              f"written ({size / 1e6:.0f} MB bag)")
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        print(f"  CPU of all child processes: {r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime:.1f} s")
        return 0 if missing == 0 else 3
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        tmp.cleanup()


if __name__ == "__main__":
    sys.exit(main())
