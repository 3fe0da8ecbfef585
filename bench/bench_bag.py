"""Bag writer and reader throughput (messages/s, MB/s) at 672 and 2480 floats, raw and zstd; repair memory.

Run: python bench/bench_bag.py [n_messages]. Figures are medians of 3 runs on a shared machine.
``python bench/bench_bag.py --repair GB`` writes a bag of about GB gigabytes, damages it as a killed
writer does (no summary, no footer, no metadata.yaml) plus 4 kB of garbage in a chunk in the middle,
and repairs it in a child process: time, MB/s and peak RSS against a child that only imports.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from soul_ao.bag.cdr import encode_frame  # noqa: E402
from soul_ao.bag.reader import iter_raw, read_arrays  # noqa: E402
from soul_ao.bag.writer import BagWriter  # noqa: E402

TOPIC = "/soul/modal_measurement"


def bench(n_floats: int, compression: str, n: int, root: Path) -> tuple[float, float, float, float, float]:
    rng = np.random.default_rng(0)
    msgs = [encode_frame(k, rng.normal(0, 50, n_floats).astype(np.float32), ["modes"]) for k in range(n)]
    mb = sum(len(m) for m in msgs) / 1e6
    w_times, r_raw, r_arr = [], [], []
    for rep in range(3):
        bag = root / f"b_{n_floats}_{compression}_{rep}"
        t0 = time.perf_counter()
        with BagWriter(bag, compression=compression) as w:
            w.add_topic(TOPIC)
            for k, m in enumerate(msgs):
                w.write(TOPIC, m, 10**18 + k * 588_000)
        w_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        count = sum(1 for _ in iter_raw(bag, [TOPIC]))
        r_raw.append(time.perf_counter() - t0)
        assert count == n
        t0 = time.perf_counter()
        s = read_arrays(bag, TOPIC)
        r_arr.append(time.perf_counter() - t0)
        assert s.data.shape == (n, n_floats)
    wt, rr, ra = (statistics.median(x) for x in (w_times, r_raw, r_arr))
    size = sum(p.stat().st_size for p in (root / f"b_{n_floats}_{compression}_0").glob("*.mcap")) / 1e6
    return n / wt, mb / wt, n / rr, n / ra, size / mb


PEAK_RSS = """
import resource, sys, time
import numpy, yaml, mcap, rosbags.rosbag2  # noqa: F401
from soul_ao.bag.repair import repair_bag
if sys.argv[1] == 'repair':
    t0 = time.perf_counter()
    report = repair_bag(sys.argv[2])
    print(f"{time.perf_counter() - t0:.3f} {report.message_count} {report.lost_bytes}", file=sys.stderr)
    print(report, file=sys.stderr)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def bench_repair(gigabytes: float, root: Path) -> None:
    """Peak RSS and speed of repair_bag on a damaged bag of about ``gigabytes`` GB."""
    bag = root / "big"
    rng = np.random.default_rng(0)
    arrays = [rng.normal(0, 50, 672).astype(np.float32) for _ in range(256)]
    n = int(gigabytes * 1e9 / (len(encode_frame(0, arrays[0], ["modes"])) + 31))
    t0 = time.perf_counter()
    with BagWriter(bag) as w:
        w.add_topic(TOPIC)
        for k in range(n):
            w.write(TOPIC, encode_frame(k, arrays[k % 256], ["modes"]), 10**18 + k * 588_000)
    mcap_file = bag / "big_0.mcap"
    size = mcap_file.stat().st_size
    print(f"wrote {n:,} messages, {size / 1e6:,.0f} MB in {time.perf_counter() - t0:.1f} s")
    os.truncate(mcap_file, size - 500_000)  # a killed writer: no summary, no footer
    (bag / "metadata.yaml").unlink()
    with open(mcap_file, "r+b") as f:  # and a corrupt block in the middle
        f.seek(size // 2)
        f.write(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    peak = {}
    for mode in ("import", "repair"):
        out = subprocess.run([sys.executable, "-c", PEAK_RSS, mode, str(bag)], capture_output=True, text=True,
                             env=env, check=True)
        peak[mode] = int(out.stdout.split()[-1]) / 1024
        if mode == "repair":
            seconds, kept, lost = out.stderr.split("\n")[0].split()
            print("\n".join(out.stderr.splitlines()[1:]))
    print(f"repair: {float(seconds):.1f} s ({size / 1e6 / float(seconds):,.0f} MB/s), {int(kept):,} of {n:,} "
          f"messages kept, {int(lost):,} B lost; peak RSS {peak['repair']:.0f} MB "
          f"(a child that only imports: {peak['import']:.0f} MB)")


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--repair":
        with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
            bench_repair(float(sys.argv[2]), Path(tmp))
        return
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20_000
    t0 = time.perf_counter()
    a = np.zeros(672, np.float32)
    for k in range(20_000):
        encode_frame(k, a, ["modes"])
    enc = 20_000 / (time.perf_counter() - t0)
    print(f"encode_frame, 672 floats: {enc:,.0f} msg/s")
    print(f"{'floats':>6} {'comp':>5} {'write msg/s':>12} {'write MB/s':>11} {'raw read msg/s':>15} {'read_arrays msg/s':>18} {'size ratio':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        for n_floats in (672, 2480):
            for comp in ("none", "zstd"):
                w, mbs, rr, ra, ratio = bench(n_floats, comp, n, Path(tmp))
                print(f"{n_floats:>6} {comp:>5} {w:>12,.0f} {mbs:>11.1f} {rr:>15,.0f} {ra:>18,.0f} {ratio:>10.3f}")


if __name__ == "__main__":
    main()
