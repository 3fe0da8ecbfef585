"""``soul-ao sim --profile FILE``: the loop runs on the file's per-mode gains and forgetting factors (the
format ``soul-ao optimize -o`` writes); a missing or invalid file exits 2 with one line naming it."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import yaml

from soul_ao.cli import main as cli
from soul_ao.config import load_config
from soul_ao.physics.controller import make_profile

#: A small, fast loop (10x10 linear pyramid, 50 controlled modes) on the default bright star.
SMALL = ["wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast"]
SETS = sum((["--set", o] for o in SMALL), [])
FRAMES = 300


def _sim(capsys, *args: str) -> tuple[int, str, str]:
    code = cli(["sim", "--frames", str(FRAMES), "--quiet", *SETS, *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _low_order_rms_nm(out: str) -> float:
    """RMS residual (nm) of modes 1-10, from the summary's "modes 1-2" and "modes 3-10" lines."""
    rms = {m.group(1): float(m.group(2)) for m in re.finditer(r"modes\s+(\S+):\s+(\S+) nm", out)}
    return float(np.hypot(rms["1-2"], rms["3-10"]))


def _profile(path: Path, gain, forgetting) -> Path:
    path.write_text(yaml.safe_dump({"gain": [float(x) for x in gain],
                                    "forgetting_factor": [float(x) for x in forgetting]}))
    return path


def test_a_profile_file_sets_the_gains_of_the_run(tmp_path, capsys) -> None:
    config = load_config(None, SMALL)
    n = config.controller.n_controlled
    code, default_out, _ = _sim(capsys)
    assert code == 0
    # The default (commissioning) gains written as a file: the same run, bit for bit (same seed).
    g0, f0 = make_profile(config.controller.profile, n, gain=config.controller.gain)
    same = _profile(tmp_path / "same.yaml", g0, f0)
    code, same_out, _ = _sim(capsys, "--profile", str(same))
    assert code == 0
    strip = lambda text: [line for line in text.splitlines()  # noqa: E731
                          if not line.startswith(("speed", "controller: profile"))]
    assert strip(same_out) == strip(default_out)
    # and says which profile it ran, with what gains (it never said it)
    said = f"gain 0.4, forgetting factor 1 on {n} controlled modes"        # commissioning: f = 1 below mode 50
    assert f"controller: profile commissioning (controller.profile), {said}" in default_out
    assert f"controller: profile {same} (--profile), {said}" in same_out
    # A quarter of the gain on a bright star (noise small): the rejection bandwidth is ~4x narrower, so the
    # temporal error of the low orders (most of the turbulence's power, least of the fitting error) grows:
    # for a Kolmogorov temporal PSD its variance scales ~ bandwidth^(-5/3) ... ^(-2/3): >= 1.5x in rms.
    low = _profile(tmp_path / "low.yaml", np.full(n, 0.1), np.ones(n))
    bag = tmp_path / "low_bag"
    code, low_out, _ = _sim(capsys, "--profile", str(low), "-o", str(bag))
    assert code == 0
    assert _low_order_rms_nm(low_out) > 1.5 * _low_order_rms_nm(default_out)
    assert f"controller: profile {low} (--profile), gain 0.1, forgetting factor 1 on {n} controlled modes" in low_out
    # The bag declares what the controller ran with: the file as its profile, and its gains.
    from soul_ao.bag.events import read_parameter_timeline

    declared = {c.name: c.value for c in read_parameter_timeline(bag) if c.source == "parameter_events:new"
                and c.node.rstrip("/").endswith("controller")}
    assert declared["profile"] == str(low)
    np.testing.assert_allclose(declared["gain"], 0.1)


def test_a_missing_or_invalid_profile_exits_2_naming_the_file(tmp_path, capsys) -> None:
    n = load_config(None, SMALL).controller.n_controlled
    bad = {
        "missing": (tmp_path / "missing.yaml", "no such file"),
        "not_yaml": (tmp_path / "not_yaml.yaml", "cannot read it as YAML"),
        "short": (_profile(tmp_path / "short.yaml", [0.3] * 3, [1.0] * 3), f"expected {n} values"),
        "unstable": (_profile(tmp_path / "unstable.yaml", [1.5] * n, [1.0] * n), "stability"),
    }
    bad["not_yaml"][0].write_text("gain: [0.1, \n  : :")
    for name, (path, why) in bad.items():
        code, out, err = _sim(capsys, "--profile", str(path))
        assert code == 2, name
        assert err.count("\n") == 1 and "Traceback" not in err, (name, err)
        assert str(path) in err and why in err, (name, err)
        assert "frames:" not in out, name                    # refused before the run
