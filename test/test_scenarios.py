"""soul-ao scenario: the command, the scenario files, and the short versions of the scenarios."""

from __future__ import annotations

import numpy as np

from soul_ao.cli import main as cli
from soul_ao.scenarios.spec import available, load_spec, merged

PNG = b"\x89PNG\r\n\x1a\n"


def test_every_scenario_file_loads_with_a_description_and_a_short_block() -> None:
    names = available()
    assert "night" in names
    for name in names:
        full, short = load_spec(name), load_spec(name, short=True)
        assert isinstance(full["description"], str) and full["description"]
        assert "short" not in full and "short" not in short
        assert short != full, f"{name}: the short block changes nothing"


def test_short_merges_mappings_and_replaces_the_rest() -> None:
    base = {"config": {"wfs": {"model": "pyramid", "n_subapertures": 40}}, "frames": 4000, "cases": [1, 2, 3]}
    out = merged(base, {"config": {"wfs": {"model": "fast"}}, "frames": 100, "cases": [1]})
    assert out == {"config": {"wfs": {"model": "fast", "n_subapertures": 40}}, "frames": 100, "cases": [1]}
    assert base["config"]["wfs"]["model"] == "pyramid"           # the file's mapping is not changed


def test_cli_lists_scenarios_and_refuses_unknown_ones(capsys, tmp_path) -> None:
    assert cli(["scenario"]) == 0
    assert "night" in capsys.readouterr().out
    assert cli(["scenario", "no_such_thing"]) == 2
    err = capsys.readouterr().err
    assert "no scenario 'no_such_thing'" in err and "night" in err
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("")
    assert cli(["scenario", "night", "--short", "-o", str(busy)]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and err.count("\n") == 1


def test_night_short_leaky_integrator_needs_less_power(tmp_path, capsys) -> None:
    """The paper's Fig. 7 direction: same seed, the L.I. moves the forces towards 0 (lower power) while
    the SR in FeII stays at the paper's ~70 % (the scenario's seeing is chosen for it)."""
    from soul_ao.bag.analysis import summarize_bag

    out = tmp_path / "night"
    assert cli(["scenario", "night", "--short", "-o", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert report in capsys.readouterr().out
    for name in ("fig6_modal.png", "fig6_psf.png", "fig7_force_histogram.png"):
        assert (out / name).read_bytes()[:8] == PNG, name
    spec = load_spec("night", short=True)
    power, residual = {}, {}
    for label in ("P_I", "L_I"):
        s = summarize_bag(out / "bags" / label, frame_rate_hz=1000.0, delay_frames=2, first_frame=spec["discard"],
                          nperseg=64)
        assert s.frames.size == spec["frames"] - spec["discard"]
        power[label], residual[label] = s.force_power, s.residual_variance_nm2
        assert np.all(s.residual_variance_nm2[:30] < 0.05 * s.pol_rms_nm[:30] ** 2)     # the loop is closed
    assert power["L_I"] < 0.95 * power["P_I"]
    # f = 1 on the first 50 modes in both: forgetting in the others leaves them (nearly) alone
    np.testing.assert_allclose(residual["L_I"][:50], residual["P_I"][:50], rtol=1e-3)
    assert residual["L_I"][100:].sum() > residual["P_I"][100:].sum()   # what forgetting costs: high orders
    rows = [line for line in report.splitlines() if line.startswith("| SR FeII")]
    strehls = [float(line.split("|")[2]) for line in rows]
    assert len(strehls) == 2 and all(0.6 < sr < 0.8 for sr in strehls), rows


def test_night_disturbed_short_runs_both_loops_with_the_files_disturbances_and_reports_what_its_bags_hold(
        tmp_path, capsys) -> None:
    """``scenario night_disturbed --short``: the night test's two runs, each with the file's
    disturbances (mis-registration, the 13 Hz tip/tilt lines, optical gain: as each bag's run record
    says), the short block's frames, both loops closed; the power saving the report prints is the one
    its bags give (measured on the 2-core VM: 21.0 %, the paper's 45 % and the 30 % goal not met)."""
    from soul_ao.bag.analysis import summarize_bag
    from soul_ao.bag.run_info import read_run

    out = tmp_path / "night_disturbed"
    assert cli(["scenario", "night_disturbed", "--short", "-o", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert report in capsys.readouterr().out
    spec = load_spec("night_disturbed", short=True)
    wanted = spec["config"]["disturbances"]
    power = {}
    for label, profile in (("P_I", "integrator"), ("L_I", "commissioning")):
        run = read_run(out / "bags" / label)
        config = run.config()
        d = config.disturbances
        assert config.controller.profile == profile and run.max_frames == spec["frames"] == 700
        assert d.optical_gain.enabled and d.misregistration.shift_x_subap == wanted["misregistration"]["shift_x_subap"]
        assert [(v.mode, v.frequency_hz, v.amplitude_nm, v.damping) for v in d.vibrations] == \
            [(v["mode"], v["frequency_hz"], v["amplitude_nm"], v["damping"]) for v in wanted["vibrations"]]
        s = summarize_bag(out / "bags" / label, frame_rate_hz=1000.0, delay_frames=2, first_frame=spec["discard"],
                          nperseg=spec["nperseg"])
        assert s.frames.size == spec["frames"] - spec["discard"]
        assert np.all(s.residual_variance_nm2[:30] < 0.05 * s.pol_rms_nm[:30] ** 2)     # the loop is closed
        power[label] = s.force_power
    saved = 100 * (1 - power["L_I"] / power["P_I"])
    assert saved > 5, power                                    # the L.I. needs less power, disturbed too
    assert f"| force power saved by L.I. vs P.I. | {saved:.1f} % | 45 % | >= 30 %: " in report, (saved, report)


def test_eris_short_the_spatial_filter_removes_aliasing(tmp_path) -> None:
    """Fig. 8's first finding: with the spatial filter the Shack-Hartmann's closed-loop residual is
    lower on the modes aliasing feeds (noiseless geometric SH: aliasing is its only error), for the
    pure and the leaky integrator alike, and the SR is higher."""
    from soul_ao.bag.reader import read_arrays

    out = tmp_path / "eris"
    assert cli(["scenario", "eris", "--short", "-o", str(out)]) == 0
    assert (out / "fig8_eris.png").read_bytes()[:8] == PNG
    spec = load_spec("eris", short=True)
    n = spec["config"]["controller"]["n_controlled"]

    def residual(label: str) -> np.ndarray:
        s = read_arrays(out / "bags" / label, "/soul/residual_modes")
        return np.sqrt(np.mean(s.data[s.frames >= spec["discard"]].astype(float) ** 2, axis=0))[:n]

    for plain, filtered in (("P_I", "P_I_filter"), ("L_I_ff", "L_I_ff_filter")):
        a, b = residual(plain), residual(filtered)
        assert np.sqrt((b[10:] ** 2).sum()) < 0.85 * np.sqrt((a[10:] ** 2).sum()), (plain, filtered)
    report = (out / "report.md").read_text()
    strehl = {line.split("|")[1].strip(): float(line.split("|")[4]) for line in report.splitlines()
              if line.startswith("| P.I.") or line.startswith("| L.I.")}
    assert strehl["P.I. + filter"] > strehl["P.I."] and strehl["L.I. (ff) + filter"] > strehl["L.I. (ff)"]
