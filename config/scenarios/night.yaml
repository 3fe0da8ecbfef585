# The paper's night test (Sec. 4, Figs. 6 and 7): guide star BD+20 1790, LUCI FeII, SR ~70 % on the sky,
# pure integrator (P.I.) against the leaky integrator (L.I.), same seed. Read by soul_ao/scenarios/night.py.
description: "Sec. 4 night test, Figs. 6-7: BD+20 1790-like star, FeII, P.I. vs L.I. (same seed): modal turbulence, residuals, PSFs, force histograms, power"
config:
  science: {band: FeII}             # LUCI's Fe II filter (1644 nm)
  guide_star: {magnitude_r: 9.3}    # [mag] BD+20 1790: V ~ 9.9, a K5 dwarf (V - R ~ 0.6): assumed, not in the paper
  atmosphere: {seeing_arcsec: 1.5}  # ["] not in the paper: chosen so that the P.I. gives SR ~ 0.70 in FeII (the paper's figure)
  wfs: {model: fast}                # the linear pyramid model (1000 frames/s here); the diffractive one runs ~30 frames/s
frames: 4000                        # per run (4 s of loop at 1 kHz)
discard: 400                        # frames left out of every statistic (the loop's bootstrap)
runs:                               # label -> overrides over config; the first is the reference
  P.I.: {controller: {profile: integrator}}
  L.I.: {controller: {profile: commissioning}}
exclude: "turbulence_opd"           # topics not recorded (regular expression): the 80x80 OPD of every frame
nperseg: 256                        # [frames] Welch segment of the PSDs
paper: {strehl: 0.70, power_reduction_percent: 45}
goal_power_reduction_percent: 30    # the goal set for the emulator: power down by at least this much
short:                              # CI: ~5 s
  frames: 700
  discard: 200
  nperseg: 128
