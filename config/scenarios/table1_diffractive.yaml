# Issue 19: Table 1's faint-star bootstrap on the diffractive pyramid beside the fast model, P.I. vs L.I.
# Read by soul_ao/scenarios/table1_diffractive.py. Argued settings only (no fitted static error).
description: "Table 1's bootstrap at R 13.5-14.3 (and a bright control) on the diffractive pyramid beside the fast model, P.I. vs L.I."
config:
  controller: {gain: 0.3}            # as table1.yaml: the paper gives no daytime gains
  asm: {limit_action: open_loop}     # LBT672's safety: a command beyond the limits flattens the shell, the loop opens
  disturbances:
    daytime: {enabled: true}         # calibration source, the ASM plays the turbulence (paper Sec. 4)
    misregistration: {shift_x_subap: 0.25}   # as table1.yaml: an assumed residual mis-registration
models:                              # each run once per WFS model, the same seed
  pyramid:                           # the diffractive pyramid: loses optical gain and linearity by itself
    wfs: {model: pyramid}
  fast:                              # the linear model with the optical-gain loss calibrated on the pyramid (table1.yaml)
    wfs: {model: fast}
    disturbances: {optical_gain: {enabled: true}}
frames: 2500                         # per run (10 s at 250 Hz, 5 s at 500 Hz)
discard: 1000                        # "during the bootstrap": frames 0-999; SR and "after" from frame 1000
closed_factor: 1.25                  # bootstrap ended: 10-frame mean residual within 1.25x the second half's median
columns:                             # Table 1's columns at R 13.5-14.3 as printed, then a bright control pair
  - {paper_column: 9,  label: P.I., profile: integrator,    magnitude_r: 14.3, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 250, paper_sr: null}
  - {paper_column: 10, label: L.I., profile: commissioning, magnitude_r: 14.3, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 250, paper_sr: 0.355}
  - {paper_column: 11, label: P.I., profile: integrator,    magnitude_r: 14.3, seeing_arcsec: 1.0, n_controlled: 300, frame_rate_hz: 250, paper_sr: null}
  - {paper_column: 12, label: L.I., profile: commissioning, magnitude_r: 14.3, seeing_arcsec: 1.0, n_controlled: 300, frame_rate_hz: 250, paper_sr: 0.306}
  - {paper_column: null, label: P.I., profile: integrator,    magnitude_r: 9.0, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 250}
  - {paper_column: null, label: L.I., profile: commissioning, magnitude_r: 9.0, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 250}
  - {paper_column: 3,  label: P.I., profile: integrator,    magnitude_r: 13.5, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 250, paper_sr: 0.472}
  - {paper_column: 4,  label: L.I., profile: commissioning, magnitude_r: 13.5, seeing_arcsec: 0.6, n_controlled: 500, frame_rate_hz: 250, paper_sr: 0.509}
  - {paper_column: 5,  label: P.I., profile: integrator,    magnitude_r: 13.5, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 500, paper_sr: 0.520}
  - {paper_column: 6,  label: L.I., profile: commissioning, magnitude_r: 13.8, seeing_arcsec: 0.6, n_controlled: 500, frame_rate_hz: 500, paper_sr: 0.530}
  - {paper_column: 7,  label: P.I., profile: integrator,    magnitude_r: 13.5, seeing_arcsec: 1.0, n_controlled: 300, frame_rate_hz: 500, paper_sr: 0.409}
  - {paper_column: 8,  label: L.I., profile: commissioning, magnitude_r: 13.8, seeing_arcsec: 1.0, n_controlled: 500, frame_rate_hz: 500, paper_sr: 0.407}
short:                               # CI: column 9-10's pair on both models, a bootstrap's first frames
  frames: 80
  discard: 40
  only: [1, 2]
