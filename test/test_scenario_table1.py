"""The ``table1`` scenario runner (``soul_ao.scenarios.table1.run``): the short version of
config/scenarios/table1.yaml runs, prints the paper's SR beside the emulator's and says whether each
loop closed; a loop the ASM's limits open is reported with the limit and the frame it happened at;
bad scenario files are refused by name.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from soul_ao.bag.reader import read_arrays

from soul_ao.errors import ConfigError
from soul_ao.scenarios import table1

SPEC_FILE = Path(__file__).resolve().parent.parent / "config" / "scenarios" / "table1.yaml"
SMALL = {"wfs": {"n_subapertures": 20, "pupil_separation_subap": 24, "detector_pixels": 60},
         "modes": {"n_modes": 150}}


def short_spec() -> dict:
    spec = yaml.safe_load(SPEC_FILE.read_text())
    spec.update(spec.pop("short"))
    return spec


def rows(report: str) -> dict[int, list[str]]:
    out = {}
    for line in report.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0].isdigit():
            out[int(cells[0])] = cells
    return out


def test_the_file_holds_the_papers_twelve_columns():
    spec = yaml.safe_load(SPEC_FILE.read_text())
    columns = spec["columns"]
    table1.check_columns(columns)
    assert len(columns) == 12
    assert [c["label"] for c in columns] == ["P.I.", "L.I."] * 6
    assert [c["paper_sr"] for c in columns] == [0.511, 0.565, 0.472, 0.509, 0.520, 0.530, 0.409, 0.407,
                                                None, 0.355, None, 0.306]
    assert {c["magnitude_r"] for c in columns} == {13.0, 13.5, 13.8, 14.3}
    assert spec["config"]["disturbances"]["daytime"]["enabled"] is True


def test_short_run_reports_the_papers_sr_beside_the_emulators(tmp_path):
    report = table1.run(short_spec(), tmp_path)
    table = rows(report)
    assert sorted(table) == [9, 10]
    assert table[10][6] == "35.5" and table[9][6] == "-"             # the paper's numbers
    # The emulator's loops both close (same seed every run: measured SR 80.6 and 81.1 % on the 2-core
    # VM), where the paper's P.I. failed to bootstrap: the report says so. Each SR is what its
    # residual implies in H (Marechal, exp(-(2 pi rms / 1650 nm)^2): the fast model's residual is
    # small-phase), so the SR column and the residual column agree.
    for n in (9, 10):
        assert table[n][-1] == "closed", table[n]
        sr_percent, rms_nm = float(table[n][7]), float(table[n][8])
        assert 50 < sr_percent <= 100, table[n]
        assert sr_percent == pytest.approx(100 * np.exp(-(2 * np.pi * rms_nm / 1650.0) ** 2), abs=2.0), table[n]
    assert "columns 9-10" in report and "paper's P.I. failed to bootstrap" in report
    assert "the emulator's closed (not reproduced)" in report
    import matplotlib.image
    image = matplotlib.image.imread(tmp_path / "table1_sr.png")              # a PNG that reads back, not blank
    assert image.ndim == 3 and min(image.shape[:2]) > 100 and image[..., :3].std() > 0.05
    # each column's bag reads back through the real reader: its forces give the report's peak
    forces = read_arrays(tmp_path / "bags" / "10_LI", "/soul/actuator_forces")
    kept = (forces.frames >= 200) & (forces.frames < 400)
    assert forces.frames[0] == 0 and forces.frames[-1] == 401
    assert round(float(np.abs(forces.data[kept]).max()) * 1e3) == int(table[10][9].split("/")[1])


def test_a_loop_opened_by_the_asm_limits_names_the_limit_and_the_frame(tmp_path):
    spec = short_spec()
    spec["config"] = {**copy.deepcopy(spec["config"]), **SMALL, "asm": {"limit_action": "open_loop",
                                                                         "force_limit_n": 0.02}}
    spec["config"]["disturbances"] = {"daytime": {"enabled": False}}       # night: the mirror starts flat
    spec["frames"], spec["discard"], spec["only"] = 60, 20, [9]
    spec["columns"] = copy.deepcopy(spec["columns"])
    for column in spec["columns"]:
        column["n_controlled"] = 100
    result = table1.run_column(9, spec, spec["columns"][8], 60, 20)
    assert result.first_violation is not None and result.first_violation[2] > 0       # force-clipped actuators
    assert result.summary.loop_opened_at_frame == result.first_violation[0]
    assert (f"force limit ({result.first_violation[2]} actuators) exceeded at frame {result.first_violation[0]}"
            in result.opened)
    report = table1.run(spec, tmp_path)
    assert rows(report)[9][7] == "-" and "ASM force limit" in rows(report)[9][-1]


@pytest.mark.parametrize("change, words", [
    (lambda s: s.pop("frames"), "frames"),
    (lambda s: s.update(discard=5000), "discard"),
    (lambda s: s["columns"][0].pop("magnitude_r"), "magnitude_r"),
    (lambda s: s["columns"][0].update(colour=1), "unknown keys"),
    (lambda s: s.update(only=[13]), "only"),
])
def test_bad_scenario_files_are_refused_by_name(tmp_path, change, words):
    spec = short_spec()
    spec["columns"] = copy.deepcopy(spec["columns"])
    change(spec)
    with pytest.raises(ConfigError, match=words):
        table1.run(spec, tmp_path)


def test_marechal_error_inverts_marechal():
    import numpy as np
    assert table1.marechal_error_nm(np.exp(-1.0), 1650.0) == pytest.approx(1650.0 / (2 * np.pi))
    assert table1.marechal_error_nm(1.0, 1650.0) == 0.0
