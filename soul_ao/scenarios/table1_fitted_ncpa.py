"""``table1_fitted_ncpa``: :mod:`.table1` with the fitted 140 nm static error of its variant file.

The runner is table1's; ``config/scenarios/table1_fitted_ncpa.yaml`` is table1.yaml plus
``disturbances.ncpa.rms_nm: 140``, a one-parameter fit of the whole table to the paper's SR (not a
measured or published number), kept apart so that ``table1`` holds argued settings only.
"""

from soul_ao.scenarios.table1 import run

__all__ = ["run"]
