# The paper's Sec. 7.2 loop closed: record with the commissioning profile, optimise per-mode gain and
# forgetting factor from the bag (soul-ao optimize's code), rerun the same seed on the written profile,
# and compare the residual change measured with the one predicted. Read by soul_ao/scenarios/optimize.py.
description: "Sec. 7.2 closed: record (commissioning), optimise g and f from the bag, rerun the same seed on the profile: predicted vs measured residual change (10x10, R = 16.5)"
config:
  wfs: {model: fast, n_subapertures: 10}  # the paper's binning-4 case (10x10 sub-apertures), linear pyramid
  modes: {n_modes: 60}                    # a 10x10 pyramid controls ~50 modes (SOUL's 10x10 mode: 54)
  controller: {n_controlled: 50, profile: commissioning}   # the start: gain 0.4, f -> 0.9 past mode 50
  guide_star: {magnitude_r: 16.5}         # [mag] the paper's 10x10 case (Sec. 7.2, a4 = 1.5e-3)
  loop: {frame_rate_hz: 300}              # [Hz] faint star, slow loop (SOUL's 10x10 mode)
frames: 18000                             # per run: 60 s of loop at 300 Hz, PSD bins of 0.3 Hz
discard: 600                              # frames left out of every statistic (the loop's bootstrap)
exclude: "turbulence_opd|mirror_opd|slopes|actuator_commands|actuator_positions|turbulence_modes|wfs_frame"
optimize: ["--nperseg", "1024"]           # soul-ao optimize options (Welch segment [frames])
goal_percent: 20                          # goal: the measured improvement within 20 % of the predicted one
short:                                    # CI: two runs of 4000 frames (~15 s)
  frames: 4000
  discard: 400
  optimize: ["--nperseg", "512"]
