# The night test (night.yaml) with the disturbances a real loop has, the same for both runs:
# P.I. against L.I., same seed. Read by soul_ao/scenarios/night_disturbed.py (the night runner).
# The seeing stays night.yaml's 1.5" (chosen for SR ~0.70 with the ideal loop); nothing here is tuned to a result.
description: "Sec. 4 night test with disturbances (mis-registration, tip/tilt vibrations, optical gain): P.I. vs L.I. force power"
config:
  science: {band: FeII}             # as night.yaml
  guide_star: {magnitude_r: 9.3}    # as night.yaml (BD+20 1790, assumed V - R)
  atmosphere: {seeing_arcsec: 1.5}  # as night.yaml
  wfs: {model: fast}                # the linear pyramid model, with the optical-gain loss below
  disturbances:
    optical_gain: {enabled: true}   # argued: a real pyramid loses sensitivity with the residual; the model is calibrated
                                    #   on the diffractive pyramid (docs/paper.md, Disturbances: g ~0.6-0.7 at 100 nm)
    misregistration: {shift_x_subap: 0.25}   # assumed, as table1.yaml: a residual WFS-to-ASM alignment error of a
                                    #   quarter sub-aperture (the loop stays stable: smallest eigenvalue 0.92 at 300 modes,
                                    #   docs/paper.md); no measured SOUL value found
    vibrations:                     # assumed: LBT's vibrations are wind-excited, mainly piston/tip/tilt, above 10 Hz
                                    #   (Boehm et al., SPIE 2016, docs/paper.md); no published LBT tip-tilt spectrum was found, so
                                    #   one lightly damped line per axis at 13 Hz (above 10 Hz, inside the 1 kHz loop's
                                    #   band) of 15 nm rms OPD each, ~1.5 mas of tilt on 8.4 m (4 x 15 nm / D)
      - {mode: 1, frequency_hz: 13.0, amplitude_nm: 15.0, damping: 0.02}
      - {mode: 2, frequency_hz: 13.0, amplitude_nm: 15.0, damping: 0.02}
    # ncpa: left at 0: the paper's on-sky SR already holds LUCI's NCPA and no size is published; table1.yaml's
    #   140 nm is a fit to Table 1, not a measurement, and would be tuning here
frames: 4000                        # as night.yaml
discard: 400
runs:
  P.I.: {controller: {profile: integrator}}
  L.I.: {controller: {profile: commissioning}}
exclude: "turbulence_opd"
nperseg: 256
paper: {strehl: 0.70, power_reduction_percent: 45}
goal_power_reduction_percent: 30
short:
  frames: 700
  discard: 200
  nperseg: 128
