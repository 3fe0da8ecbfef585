"""The ``table1_diffractive`` scenario (issue 19): Table 1's bootstrap on the diffractive pyramid beside
the fast model; and table1's fitted static error kept in its own labelled variant."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from soul_ao.errors import ConfigError
from soul_ao.scenarios import table1_diffractive as scenario
from soul_ao.scenarios.spec import load_spec, runner

PNG = b"\x89PNG\r\n\x1a\n"


def test_bootstrap_end_is_where_the_running_mean_reaches_the_late_level():
    frames = np.arange(400)
    residual = 100.0 + 900.0 * np.exp(-frames / 20.0)        # open loop 1000 nm, converged 100 nm
    end = scenario.bootstrap_end_frame(residual, 1.25)
    # the 10-frame mean over frames end-9 .. end first reaches 125 nm: 900 exp(-t/20) ~ 25 near t = 72
    assert 70 <= end <= 85
    assert residual[end - 9:end + 1].mean() <= 125.0 < residual[end - 10:end].mean()
    assert scenario.bootstrap_end_frame(np.full(400, 800.0), 1.25) is None     # never converged
    growing = 100.0 * np.exp(frames / 200.0)                                   # diverging
    assert scenario.bootstrap_end_frame(growing, 1.25) is None


def test_short_run_reports_both_models_for_the_r_14_3_pair(tmp_path):
    spec = load_spec("table1_diffractive", short=True)
    report = runner("table1_diffractive")(spec, tmp_path)
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in report.splitlines()
            if line.startswith("| 1 ") or line.startswith("| 2 ")]
    assert [(r[1], r[2]) for r in rows] == [("P.I. col 9", "pyramid"), ("P.I. col 9", "fast"),
                                            ("L.I. col 10", "pyramid"), ("L.I. col 10", "fast")]
    for r in rows:
        assert r[3] == "14.3" and r[5] == "300" and r[6] == "250"
        assert r[7].startswith("closed at frame") or "at frame" in r[7]
        during, after = (float(x) for x in r[9].split("/"))
        assert during > 0 and after > 0
    # the same seed: P.I. and L.I. meet the same disturbance before their commands differ, so the
    # bootstrap's peak (the first frames', the ASM playing the open-loop turbulence) is the same
    during = [r[8].split("/")[0] for r in rows]
    assert during[0] == during[2] and during[1] == during[3]
    assert report.count("command rms P.I. / L.I. largest at modes") == 2
    assert (tmp_path / "pair_01_02.png").read_bytes()[:8] == PNG


def test_one_run_counts_only_the_controlled_modes_and_splits_the_peaks_at_discard():
    spec = load_spec("table1_diffractive", short=True)
    column = spec["columns"][0]
    run = scenario.run_one("fast", spec, column, 30, 10, 1.25)
    assert run.residual_nm.shape == (30,) and np.all(run.residual_nm > 0)
    assert np.all(run.command_rms_nm[column["n_controlled"]:] == 0)         # uncontrolled modes never commanded
    assert np.all(run.command_rms_nm[:column["n_controlled"]] > 0)
    assert run.peak_force_n[0] >= run.peak_force_n[1] > 0                     # open loop's disturbance is the peak


@pytest.mark.parametrize("change, words", [
    (lambda s: s.pop("models"), "models"),
    (lambda s: s.update(discard=0), "discard"),
    (lambda s: s.update(closed_factor=1.0), "closed_factor"),
    (lambda s: s["columns"][0].pop("paper_column"), "paper_column"),
    (lambda s: s["columns"][0].pop("seeing_arcsec"), "seeing_arcsec"),
    (lambda s: s.update(only=[99]), "only"),
])
def test_bad_files_are_refused_by_name(tmp_path, change, words):
    spec = copy.deepcopy(load_spec("table1_diffractive", short=True))
    change(spec)
    with pytest.raises(ConfigError, match=words):
        scenario.run(spec, tmp_path)


def test_table1_keeps_argued_settings_and_the_fitted_error_is_a_labelled_variant():
    """issue 19: the fitted 140 nm static error is not in the default scenario, only in its variant,
    which differs from table1 by that one key (and its description, which says it is fitted)."""
    base, variant = load_spec("table1"), load_spec("table1_fitted_ncpa")
    assert "ncpa" not in base["config"]["disturbances"]
    assert variant["config"]["disturbances"]["ncpa"] == {"rms_nm": 140.0}
    assert "FITTED" in variant["description"]
    stripped = copy.deepcopy(variant)
    del stripped["config"]["disturbances"]["ncpa"]
    assert {k: v for k, v in stripped.items() if k != "description"} == \
        {k: v for k, v in base.items() if k != "description"}
    from soul_ao.scenarios import table1
    assert runner("table1_fitted_ncpa") is table1.run
