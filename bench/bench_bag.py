"""Bag writer and reader throughput (messages/s, MB/s) at 672 and 2480 floats, raw and zstd.

Run: python bench/bench_bag.py [n_messages]. Figures are medians of 3 runs on a shared machine.
"""

from __future__ import annotations

import statistics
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


def main() -> None:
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
