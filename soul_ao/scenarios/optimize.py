"""``optimize``: the paper's Sec. 7.2 circle closed: record, optimise the gains from the bag, rerun, measure.

1. ``start``: a run with the configuration's profile (``controller.profile``), recorded into
   ``bags/start`` (``modal_measurement``, ``modal_command`` and the true ``residual_modes`` kept).
2. The optimiser of ``soul-ao optimize`` (:func:`soul_ao.bag.optimization.optimize_bag`, with the
   options ``optimize`` of the file and ``--first-frame discard``) on that bag, given the scenario's
   configuration: per mode the disturbance PSDs and the ``(g, f)`` minimising the predicted residual;
   the profile is written to ``optimized_profile.yaml`` (what ``optimize -o`` writes).
3. ``optimized``: the same seed (same turbulence and noise, frame for frame) with the controller on
   that file, loaded as the controller's ``profile`` parameter loads it
   (:meth:`soul_ao.loop.LockstepLoop.load_profile`), recorded into ``bags/optimized``.

The report gives per mode group (SOUL's 30/70/100/300 over the controlled modes) and in total the
mean-square true residual (nm^2, frames from ``discard`` on) of both runs, the change the optimiser
predicted (its model of the recorded gains against its optimum) and the change measured, in nm^2 and
in percent; whether the measured improvement is within ``goal_percent`` (default 20 %) of the
predicted one; the fits of the optimised forgetting factors to the paper's three forms beside the
paper's coefficients; and the optimiser's own printout.

Keys besides ``description``/``config``/``short``: ``frames``, ``discard``, ``exclude`` (topics not
recorded; the optimiser's three must stay), ``optimize`` (list of ``soul-ao optimize`` options, e.g.
``["--nperseg", "1024"]``), ``goal_percent``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soul_ao.bag.analysis import mode_groups
from soul_ao.bag.reader import read_arrays
from soul_ao.errors import ConfigError
from soul_ao.scenarios.runs import fmt, markdown_table, run_recorded, scenario_config
from soul_ao.scenarios.spec import require

NAME = "optimize"
PROFILE_FILE = "optimized_profile.yaml"
#: Topics the optimiser reads; ``exclude`` may not remove them.
NEEDED = ("modal_measurement", "modal_command", "residual_modes")


@dataclass
class GroupChange:
    """Mean-square residual (nm^2) of one mode group: predicted and measured, before and after."""

    label: str
    predicted_start_nm2: float
    predicted_optimized_nm2: float
    measured_start_nm2: float
    measured_optimized_nm2: float

    @property
    def predicted_change_nm2(self) -> float:
        return self.predicted_optimized_nm2 - self.predicted_start_nm2

    @property
    def measured_change_nm2(self) -> float:
        return self.measured_optimized_nm2 - self.measured_start_nm2

    def percent(self, change_nm2: float, reference_nm2: float) -> float:
        return 100.0 * change_nm2 / reference_nm2 if reference_nm2 > 0 else float("nan")

    @property
    def mismatch_percent(self) -> float:
        """|measured - predicted change| in percent of |predicted change|."""
        return self.percent(abs(self.measured_change_nm2 - self.predicted_change_nm2), abs(self.predicted_change_nm2))


def mean_square_residual_nm2(bag: Path, n_modes: int, first_frame: int) -> np.ndarray:
    """Per mode (the first ``n_modes``) mean square of the bag's true residual ``residual_modes``
    (nm^2, mean included), over frames >= ``first_frame``."""
    series = read_arrays(bag, "/soul/residual_modes")
    rows = series.frames >= first_frame
    return np.mean(series.data[rows, :n_modes].astype(np.float64) ** 2, axis=0)


def run(spec: dict, output_dir: Path) -> str:
    from soul_ao.bag.optimization import format_report, optimize_bag, paper_fits, write_profile
    from soul_ao.commands.optimize import parse                  # the file's options are the command's
    from soul_ao.physics.optimizer import fit_forgetting_curves

    frames = require(spec, "frames", int, NAME)
    discard = require(spec, "discard", int, NAME)
    options = [str(o) for o in spec.get("optimize") or []]
    goal = float(spec.get("goal_percent", 20.0))
    exclude = str(spec.get("exclude", ""))
    if not 0 <= discard < frames - 256:
        raise ConfigError(f"scenario {NAME}: discard must be in [0, frames - 256) (the optimiser's PSDs need "
                          f"frames), got {discard} of {frames}")
    config = scenario_config(spec)
    if exclude:
        import re
        dropped = [t for t in NEEDED if re.search(exclude, f"/soul/{t}")]
        if dropped:
            raise ConfigError(f"scenario {NAME}: exclude {exclude!r} drops {', '.join(dropped)}, which the "
                              "optimiser and the comparison need")
    bags = output_dir / "bags"
    start = run_recorded("start", config, frames, discard, bags, exclude=exclude)
    result = optimize_bag(parse([str(start.bag), "--first-frame", str(discard), *options]), config,
                          "the scenario's (config/scenarios/optimize.yaml)")
    profile = output_dir / PROFILE_FILE
    write_profile(profile, result)
    optimized = run_recorded("optimized", config, frames, discard, bags, exclude=exclude, profile=str(profile))

    n = result.optimized.gain.size
    predicted_start = result.predicted_recorded_nm2
    if predicted_start is None:
        raise ConfigError(f"scenario {NAME}: the optimiser found no recorded gains in {start.bag} "
                          f"({result.recorded_source})")
    predicted_new = result.optimized.residual_nm2
    measured_start = mean_square_residual_nm2(start.bag, n, discard)
    measured_new = mean_square_residual_nm2(optimized.bag, n, discard)
    groups = mode_groups(n) + [slice(0, n)]
    changes = [GroupChange("all" if i == len(groups) - 1 else f"{g.start + 1}-{g.stop}",
                           float(predicted_start[g].sum()), float(predicted_new[g].sum()),
                           float(measured_start[g].sum()), float(measured_new[g].sum()))
               for i, g in enumerate(groups)]
    total = changes[-1]
    improved = total.predicted_change_nm2 < 0 and total.measured_change_nm2 < 0
    met = improved and total.mismatch_percent <= goal

    c = config
    lines = [f"# Scenario optimize: {spec['description']}", "",
             f"Same seed for both runs; {frames} frames at {c.loop.frame_rate_hz:g} Hz, the first {discard} left out; "
             f"WFS model {c.wfs.model}, {c.wfs.n_subapertures}x{c.wfs.n_subapertures}, {n} controlled modes, "
             f"R = {c.guide_star.magnitude_r:g}, seeing {c.atmosphere.seeing_arcsec:g}\", delay "
             f"{c.loop.delay_frames} frames. Start: profile {c.controller.profile} (gain {c.controller.gain:g}); "
             f"optimised: `{PROFILE_FILE}` (written by the optimiser from `bags/start`, loaded as the controller's "
             "profile parameter loads it). Residual: the mean square of the true residual per mode "
             "(`residual_modes`), summed over the group.", "",
             "## Residual per mode group (nm^2): predicted by the optimiser's model, measured in the runs", ""]
    rows = []
    for ch in changes:
        rows.append((ch.label, fmt(ch.predicted_start_nm2, ".4g"), fmt(ch.measured_start_nm2, ".4g"),
                     fmt(ch.predicted_optimized_nm2, ".4g"), fmt(ch.measured_optimized_nm2, ".4g"),
                     f"{fmt(ch.predicted_change_nm2, '+.4g')} ({fmt(ch.percent(ch.predicted_change_nm2, ch.predicted_start_nm2), '+.1f')} %)",
                     f"{fmt(ch.measured_change_nm2, '+.4g')} ({fmt(ch.percent(ch.measured_change_nm2, ch.measured_start_nm2), '+.1f')} %)",
                     f"{fmt(ch.mismatch_percent, '.1f')} %"))
    lines += [markdown_table(("modes", "start: predicted", "start: measured", "optimised: predicted",
                              "optimised: measured", "predicted change", "measured change",
                              "|measured - predicted| / |predicted|"), rows), ""]
    verdict = "met" if met else "NOT met"
    lines += [f"Total over {n} modes: predicted change {total.predicted_change_nm2:+.4g} nm^2 "
              f"({total.percent(total.predicted_change_nm2, total.predicted_start_nm2):+.1f} %), measured "
              f"{total.measured_change_nm2:+.4g} nm^2 "
              f"({total.percent(total.measured_change_nm2, total.measured_start_nm2):+.1f} %): the measured improvement "
              f"is {total.mismatch_percent:.1f} % off the predicted one; goal within {goal:g} %: "
              f"**{verdict}**." + ("" if improved else " (no improvement measured or predicted)"), "",
              f"Runs: start SR {c.science.band} {fmt(start.summary.long_exposure_strehl, '.3f')}, residual rms "
              f"{fmt(start.summary.residual_rms_nm, '.1f')} nm; optimised SR "
              f"{fmt(optimized.summary.long_exposure_strehl, '.3f')}, residual rms "
              f"{fmt(optimized.summary.residual_rms_nm, '.1f')} nm (modal + fitting, all modes).", ""]
    paper = paper_fits()
    fit_rows = [(fit.form, ", ".join(f"{k} = {v:.3g}" for k, v in zip(fit.names, fit.values)), f"{fit.rms:.2g}",
                 paper[fit.names[0]]) for fit in fit_forgetting_curves(result.optimized.forgetting_factor)]
    opt = result.optimized
    lines += ["## Optimised forgetting factor versus mode number x: fits of the paper's forms (Sec. 7.2)", "",
              f"Optimised gains {opt.gain.min():.3f}-{opt.gain.max():.3f}, forgetting factors "
              f"{opt.forgetting_factor.min():.5f}-{opt.forgetting_factor.max():.5f}.", "",
              markdown_table(("form", "emulator", "rms of fit", "paper"), fit_rows), "",
              "## The optimiser's printout (soul-ao optimize bags/start --first-frame "
              f"{discard}{' ' + ' '.join(options) if options else ''})", "", "```", format_report(result), "```", "",
              f"Profile: `{PROFILE_FILE}` (`soul-ao sim --profile {PROFILE_FILE}`, or `soul-ao param set controller "
              f"profile {PROFILE_FILE}` on a running graph); bags under `bags/`."]
    return "\n".join(lines) + "\n"
