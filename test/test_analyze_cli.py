"""``soul-ao analyze`` / ``compare`` / ``bag`` on synthetic bags: known variances, force power, errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from soul_ao.bag.cdr import encode_frame
from soul_ao.bag.writer import BagWriter
from soul_ao.cli import main as cli

FS = 1000.0
N_FRAMES = 2000
N_MODES = 50
SIGMA_NM = 10.0  # per-mode residual rms: group 1-30 variance 30 * 100 = 3000 nm^2, group 31-50 2000 nm^2
T0 = 1_700_000_000_000_000_000


def _string_cdr(text: str) -> bytes:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_KILTED)
    return bytes(store.serialize_cdr(store.types["std_msgs/msg/String"](data=text), "std_msgs/msg/String"))


def _write_run(path: Path, force_scale: float, seed: int, skip_strehl: set[int] = frozenset(),
               n_frames: int = N_FRAMES, first: int = 0) -> Path:
    """A run: white residual modes (sigma 10 nm), commands, forces (0.01 N rms x scale), SR, an event."""
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(seed)
    res = rng.normal(0.0, SIGMA_NM, (n_frames, N_MODES)).astype(np.float32)
    cmd = rng.normal(0.0, 50.0, (n_frames, N_MODES)).astype(np.float32)
    forces = (rng.normal(0.0, 0.01, (n_frames, 672)) * force_scale).astype(np.float32)
    store = get_typestore(Stores.ROS2_KILTED)
    with BagWriter(path) as w:
        for topic in ("modal_measurement", "modal_command", "actuator_forces", "strehl"):
            w.add_topic(f"/soul/{topic}")
        text, _ = store.generate_msgdef("std_msgs/msg/String", ros_version=2)
        w.add_topic("/soul/loop_events", "std_msgs/msg/String", definition=text,
                    type_hash=store.hash_rihs01("std_msgs/msg/String"))
        for k in range(n_frames):
            t = T0 + k * 1_000_000
            f = first + k
            w.write("/soul/modal_measurement", encode_frame(f, res[k], ["modes"]), t)
            w.write("/soul/modal_command", encode_frame(f, cmd[k], ["modes"]), t)
            w.write("/soul/actuator_forces", encode_frame(f, forces[k], ["actuators"]), t)
            if k not in skip_strehl:
                w.write("/soul/strehl", encode_frame(f, np.array([0.5 + 1e-4 * k, 100.0]), ["values"]), t)
            if k == 500:
                event = {"node": "/soul/controller", "event": "parameters", "frame": 500, "stamp_ns": t,
                         "changes": {"gain": [0.3] * N_MODES}}
                w.write("/soul/loop_events", _string_cdr(json.dumps(event)), t)
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("runs")
    return _write_run(d / "a", 1.0, seed=1), _write_run(d / "b", 0.9, seed=2, skip_strehl=set(range(1000, 1005)))


def _group_var(out: str, label: str) -> float:
    m = re.search(rf"^\s+{label}\s+([0-9.e+]+)\s", out, re.M)
    assert m, f"no row {label} in:\n{out}"
    return float(m.group(1))


def test_analyze_recovers_known_variance_and_reports(runs, tmp_path: Path, capsys) -> None:
    a, _ = runs
    plots = tmp_path / "plots"
    assert cli(["analyze", str(a), "--set", "controller.n_controlled=50", "--plots", str(plots)]) == 0
    out = capsys.readouterr().out
    # sample variance of 2000 x 30 Gaussian values: relative std sqrt(2 / 60000) = 0.6 %; 3 % tolerance
    assert _group_var(out, "1-30") == pytest.approx(30 * SIGMA_NM**2, rel=0.03)
    assert _group_var(out, "31-50") == pytest.approx(20 * SIGMA_NM**2, rel=0.03)
    # white residual: half of its power below a quarter of the frame rate (250 Hz), within 5 %
    row = re.search(r"^\s+1-30\s+\S+\s+\S+\s+\S+\s+\S+\s+([0-9.]+)", out, re.M)
    assert row and float(row.group(1)) == pytest.approx(250.0, rel=0.05)
    # SR from the topic: mean of 0.5 + 1e-4 k over k = 0..1999 = 0.59995
    assert re.search(r"mean per-frame SR .*: 0\.599[89]|mean per-frame SR .*: 0\.6000", out)
    # force power = 672 x (0.01 N)^2 = 0.0672 N^2 within 2 %
    power = float(re.search(r"power ([0-9.e+-]+) N\^2 \(mean over frames of the sum over the 672 actuators", out).group(1))
    assert power == pytest.approx(672 * 1e-4, rel=0.02)
    # the recorded gain change (loop_events, frame 500) is in the timeline and feeds the theory
    assert re.search(r"frame 500\s+/soul/controller\s+gain = \[50 values, 0\.3\.\.0\.3\]\s+"
                     r"\[took effect at frame 500 \(the set itself was not recorded\)\]", out)
    assert "parameter changes during the run: 1\n" in out
    assert "theory for g, f from config+loop_events, last change at frame 500; g 0.3..0.3" in out
    assert "/soul/strehl: none" in out
    assert sorted(p.name for p in plots.iterdir()) == ["force_histogram.png", "modal_rms.png", "residual_psd.png",
                                                      "rtf.png", "strehl.png"]


def test_compare_power_difference_sign_and_size(runs, tmp_path: Path, capsys) -> None:
    a, b = runs
    assert cli(["compare", str(a), str(b), "--labels", "pure", "leaky", "--plots", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    # forces of B are 0.9 x A's statistics: power ratio 0.81, i.e. -19 % (sampling: +-0.5 %)
    diff = float(re.search(r"difference ([+-][0-9.]+) % \(leaky vs pure\)", out).group(1))
    assert diff == pytest.approx(-19.0, abs=1.0)
    assert re.search(r"force power \[N\^2\]\s+\S+\s+\S+\s+-1[89]\.\d %", out)
    assert (tmp_path / "fig5_6_modal.png").stat().st_size > 10_000
    assert (tmp_path / "fig7_force_histogram.png").stat().st_size > 10_000


def test_gap_reported_and_longest_run_used(runs, capsys) -> None:
    _, b = runs
    assert cli(["analyze", str(b)]) == 0
    out = capsys.readouterr().out
    assert "/soul/strehl: 5 missing frame(s), first [1000, 1001, 1002, 1003, 1004]" in out
    assert "frames 0..999 (1000 used)" in out


def test_bad_bags_exit_2_naming_them(runs, tmp_path: Path, capsys) -> None:
    assert cli(["analyze", str(tmp_path / "nothing")]) == 2
    assert f"bag {tmp_path / 'nothing'} does not exist" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    (corrupt / "corrupt_0.mcap").write_bytes(b"not an mcap file at all")
    assert cli(["analyze", str(corrupt)]) == 2
    assert f"cannot open bag {corrupt}" in capsys.readouterr().err
    a, _ = runs
    assert cli(["analyze", str(a), "--residual-topic", "residual_modes"]) == 2
    assert "has no residual topic /soul/residual_modes" in capsys.readouterr().err
    assert cli(["bag", "info", str(tmp_path / "nothing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_analyze_takes_several_bags_and_without_one_the_newest_under_bags(runs, tmp_path: Path, capsys,
                                                                        monkeypatch) -> None:
    import os
    import shutil

    a, b = runs
    assert cli(["analyze", str(a), str(b), "--plots", str(tmp_path / "p")]) == 0
    out = capsys.readouterr().out
    assert f"bag {a}: frames 0..1999" in out and f"bag {b}: frames 0..999" in out
    assert (tmp_path / "p" / a.name / "modal_rms.png").exists() and (tmp_path / "p" / b.name / "rtf.png").exists()
    bags = tmp_path / "bags"
    bags.mkdir()
    old, new = shutil.copytree(b, bags / "soul_old"), shutil.copytree(a, bags / "soul_new")
    os.utime(old, (1_000_000_000, 1_000_000_000))
    monkeypatch.chdir(tmp_path)
    assert cli(["analyze"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"(no bag given: the newest under bags/, {Path('bags') / 'soul_new'})")
    assert "frames 0..1999 (2000 used)" in out
    monkeypatch.chdir(tmp_path / "p")
    assert cli(["analyze"]) == 2
    assert "no bag given and no bags/ folder here" in capsys.readouterr().err


def test_compare_of_runs_of_different_lengths_uses_the_common_frames_and_fills_every_difference(
        runs, tmp_path: Path, capsys) -> None:
    a, _ = runs
    short = _write_run(tmp_path / "short", 0.9, seed=3, n_frames=1200)
    assert cli(["compare", str(a), str(short)]) == 0
    out = capsys.readouterr().out
    assert "note: A has frames 0..1999, B 0..1199: both are compared over their common frames 0..1199 (1200)" in out
    assert f"A: {a} (1200 frames, 0..1199)" in out
    # every row has its difference filled: SR, residual variance, force RMS, force power
    for row in ("SR (mean per-frame Marechal)", "residual variance [nm^2]", "force RMS [N]", "force power [N^2]"):
        assert re.search(rf"^{re.escape(row)}\s+\S+\s+\S+\s+[+-]\d+\.\d %$", out, re.M), (row, out)
    # SR of both from the topic: mean of 0.5 + 1e-4 k over k = 0..1199 = 0.55995 in both: 0.0 %
    assert re.search(r"^SR \(mean per-frame Marechal\)\s+0\.5(599|600)\s+0\.5(599|600)\s+\+0\.0 %$", out, re.M), out
    # no frame in common: refused with the reason
    late = _write_run(tmp_path / "late", 1.0, seed=4, n_frames=300, first=3000)
    assert cli(["compare", str(a), str(late)]) == 2
    assert f"{a} (frames 0..1999) and {late} (frames 3000..3299) have no frame in common" in capsys.readouterr().err


def test_a_real_time_run_analysed_at_another_rate_is_warned(tmp_path: Path, capsys) -> None:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_KILTED)
    path = tmp_path / "rt"
    rng = np.random.default_rng(5)
    with BagWriter(path) as w:
        w.add_topic("/soul/modal_measurement")
        text, _ = store.generate_msgdef("std_msgs/msg/String", ros_version=2)
        w.add_topic("/soul/loop_diagnostics", "std_msgs/msg/String", definition=text,
                    type_hash=store.hash_rihs01("std_msgs/msg/String"))
        for k in range(600):
            t = T0 + k * 4_000_000                                   # 250 Hz
            w.write("/soul/modal_measurement", encode_frame(k, rng.normal(0, 10, N_MODES), ["modes"]), t)
            if k % 250 == 0:
                for node in ("/soul/asm", "/soul/controller"):
                    d = {"node": node, "pacing": "realtime", "frames": k + 1, "rate_hz": 249.0 if k else 80.0}
                    w.write("/soul/loop_diagnostics", _string_cdr(json.dumps(d)), t)
    assert cli(["analyze", str(path)]) == 0
    out = capsys.readouterr().out
    assert ("warning: the nodes of this real-time run ran at ~249 frames/s (recorded loop_diagnostics), but the "
            "analysis uses 1000 Hz") in out and "--frame-rate 249" in out
    assert cli(["analyze", str(path), "--frame-rate", "250"]) == 0
    assert "warning: the nodes" not in capsys.readouterr().out
