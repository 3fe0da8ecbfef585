# A labelled variant of table1.yaml: the same columns and argued settings plus a FITTED 140 nm static error
# (a one-parameter fit of the whole table, not a measurement). Read by soul_ao/scenarios/table1_fitted_ncpa.py.
description: "Table 1 with a FITTED 140 nm static error (one-parameter fit to the paper's SR, not a measurement): table1's columns and settings"
config:
  wfs: {model: fast}                 # the linear pyramid model, with its optical-gain loss (below)
  controller: {gain: 0.3}            # the paper does not give the daytime gains: 0.3 on every mode, as bench/bench_paper.py
  asm: {limit_action: open_loop}     # LBT672's safety: a command beyond the limits flattens the shell, the loop opens
  disturbances:
    daytime: {enabled: true}         # calibration source (no atmosphere in the light path), the ASM plays the turbulence
    optical_gain: {enabled: true}    # a real pyramid loses sensitivity with the residual (calibrated on the diffractive model)
    misregistration: {shift_x_subap: 0.25}   # assumed residual WFS-to-ASM mis-registration of a quarter sub-aperture
    ncpa: {rms_nm: 140.0}            # FITTED, not argued: a static error the loop copies into the science path (wrong
                                     #   reference slopes); without it every column's SR implies 185-237 nm beyond ours,
                                     #   whatever R, seeing, modes or rate; one number for all columns, chosen from a scan
                                     #   of 0 / 100 / 140 / 200 nm against the whole table (docs/paper.md)
frames: 3000                         # per column (6 s at 500 Hz, 12 s at 250 Hz)
discard: 1000                        # the bootstrap, left out of SR and forces
goal_sr_points: 10                   # goal: SR within 10 points of the paper's
record: false                        # true: each column into bags/<number>_<label> (~50 MB a column of 3000 frames)
exclude: "turbulence_opd|mirror_opd|slopes"   # topics not recorded: the 80x80 maps (flat in the daytime test), the slopes
columns:                             # the paper's columns as printed (the L.I. of 5-6 and 7-8 ran at R = 13.8)
  - {label: P.I., profile: integrator,    magnitude_r: 13.0, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 500, paper_sr: 0.511}
  - {label: L.I., profile: commissioning, magnitude_r: 13.0, seeing_arcsec: 0.6, n_controlled: 500, frame_rate_hz: 500, paper_sr: 0.565}
  - {label: P.I., profile: integrator,    magnitude_r: 13.5, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 250, paper_sr: 0.472}
  - {label: L.I., profile: commissioning, magnitude_r: 13.5, seeing_arcsec: 0.6, n_controlled: 500, frame_rate_hz: 250, paper_sr: 0.509}
  - {label: P.I., profile: integrator,    magnitude_r: 13.5, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 500, paper_sr: 0.520}
  - {label: L.I., profile: commissioning, magnitude_r: 13.8, seeing_arcsec: 0.6, n_controlled: 500, frame_rate_hz: 500, paper_sr: 0.530}
  - {label: P.I., profile: integrator,    magnitude_r: 13.5, seeing_arcsec: 1.0, n_controlled: 300, frame_rate_hz: 500, paper_sr: 0.409}
  - {label: L.I., profile: commissioning, magnitude_r: 13.8, seeing_arcsec: 1.0, n_controlled: 500, frame_rate_hz: 500, paper_sr: 0.407}
  - {label: P.I., profile: integrator,    magnitude_r: 14.3, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 250, paper_sr: null}
  - {label: L.I., profile: commissioning, magnitude_r: 14.3, seeing_arcsec: 0.6, n_controlled: 300, frame_rate_hz: 250, paper_sr: 0.355}
  - {label: P.I., profile: integrator,    magnitude_r: 14.3, seeing_arcsec: 1.0, n_controlled: 300, frame_rate_hz: 250, paper_sr: null}
  - {label: L.I., profile: commissioning, magnitude_r: 14.3, seeing_arcsec: 1.0, n_controlled: 300, frame_rate_hz: 250, paper_sr: 0.306}
short:                               # CI: one pair at R = 14.3, few hundred frames
  frames: 400
  discard: 200
  only: [9, 10]
  record: true
