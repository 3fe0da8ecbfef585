"""docs/interface.md section 9's recipe of the built-in controller's arithmetic (which step in float32,
which in float64), run on the calibration export, gives the built-in controller's outputs bit for
bit: what a replacement node needs to match it exactly, not only to float32 rounding."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from soul_ao.commands.calibrate import export_calibration
from soul_ao.config import load_config
from soul_ao.loop import LockstepLoop
from soul_ao.system import SoulSystem

DOC = Path(__file__).resolve().parents[1] / "docs" / "interface.md"
SMALL = ("wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast")


def documented_recipe() -> str:
    """The python block of section 9 of docs/interface.md."""
    section = DOC.read_text().split("## 9. Determinism", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_documented_recipe_on_the_export_gives_the_built_in_controllers_bits(tmp_path):
    config = load_config(None, list(SMALL))
    loop = LockstepLoop(SoulSystem.build(config))
    loop.controller.set_gains(gain_scale=0.8)                     # gain_scale takes part in g
    results = [loop.step() for _ in range(60)]                   # the loop's own slopes, closed loop
    export_calibration(SoulSystem.build(config), tmp_path)
    with np.load(tmp_path / "calibration.npz") as cal:
        arrays = {k: cal[k] for k in ("B", "M", "gain", "forgetting_factor")}
    recipe = documented_recipe()
    setup, per_frame = recipe.split("# each frame, s = the slopes message (float32):\n")
    scope = {"np": np, "B": arrays["B"], "M": arrays["M"], "gain": arrays["gain"],
             "f": arrays["forgetting_factor"], "gain_scale": 0.8, "n_controlled": config.controller.n_controlled,
             "n_modes": arrays["B"].shape[0]}
    exec(setup, scope)                                            # noqa: S102 - the document's own code
    assert not np.array_equal(results[-1].controller.commands_nm, 0)
    for r in results:
        scope["s"] = r.wfs.slopes
        exec(per_frame, scope)                                    # noqa: S102
        np.testing.assert_array_equal(scope["c"], r.controller.commands_nm)
        np.testing.assert_array_equal(scope["bs"].astype(np.float32), r.controller.modal_measurement_nm)
        np.testing.assert_array_equal(scope["m"].astype(np.float32), r.controller.modal_command_nm)
