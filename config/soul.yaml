# soul_ao built-in default configuration: SOUL, the pyramid AO system of the LBT.
# Units are in the key names or the comments. Every key is checked on load: an unknown key,
# a wrong type or an impossible value is an error naming the key.
seed: 1                          # random seed of turbulence and detector noise

loop:
  frame_rate_hz: 1000.0          # [Hz] loop rate; SOUL runs 250 Hz .. 1.7 kHz, 1 kHz is our default
  delay_frames: 2                # [frames] total loop delay (SOUL: 2)

telescope:
  diameter_m: 8.222              # [m] LBT primary, as seen by SOUL
  obscuration: 0.111             # central obscuration, fraction of the diameter

atmosphere:
  seeing_arcsec: 0.8             # ["] seeing FWHM at 500 nm (r0 = 12.6 cm)
  outer_scale_m: 40.0            # [m] von Karman outer scale L0
  layers:                        # altitude [m], Cn2 weight, wind speed [m/s] and direction [deg]
    - {altitude_m: 119.0, weight: 0.70, wind_speed_m_s: 2.0, wind_direction_deg: 0.0}
    - {altitude_m: 837.0, weight: 0.06, wind_speed_m_s: 4.0, wind_direction_deg: 90.0}
    - {altitude_m: 3045.0, weight: 0.14, wind_speed_m_s: 6.0, wind_direction_deg: 180.0}
    - {altitude_m: 12780.0, weight: 0.10, wind_speed_m_s: 25.0, wind_direction_deg: 270.0}

guide_star:
  magnitude_r: 9.0               # [mag] R-band magnitude of the natural guide star
  zero_point_photons_s_m2_nm: 7.0e+7 # [photons/s/m^2/nm] R = 0 (Bessell R, 640 nm)

wfs:
  model: fast                    # pyramid (diffractive) | shack_hartmann (geometric) | fast (linear)
  n_subapertures: 40             # sub-apertures across the pupil
  pixels_per_subaperture: 2      # phase samples per sub-aperture (pupil grid = 40 x this)
  pupil_separation_subap: 48     # [sub-apertures] centre-to-centre distance of the pyramid's pupils
  detector_pixels: 120           # [pixels] detector side (1 pixel per sub-aperture)
  modulation_lambda_over_d: 3.0  # [lambda/D] modulation radius
  modulation_points: 20          # points on the modulation circle (>= 2 pi x radius)
  wavelength_nm: 750.0           # [nm] WFS band centre
  bandwidth_nm: 300.0            # [nm] WFS band width
  throughput: 0.32               # detector QE x optical throughput
  spatial_filter: false          # shack_hartmann only: focal-plane stop of lambda/d against aliasing (ERIS, Fig. 8)

detector:
  read_noise_e: 0.5              # [e- rms] per pixel per frame (EMCCD, input-referred)
  excess_noise: true             # EMCCD excess noise factor F^2 = 2 (false: F = 1)
  dark_e_per_pixel_s: 0.0        # [e-/pixel/s] dark current
  background_photons_per_pixel_s: 0.0  # [photons/pixel/s] sky background

asm:
  n_actuators: 672               # LBT672 voice-coil actuators
  coupling: 0.15                 # influence function value at the neighbouring actuator
  stroke_limit_nm: 30000.0       # [nm] |position| limit of each actuator (mirror surface)
  force_limit_n: 1.0             # [N] |force| limit of each actuator
  limit_action: clip             # clip | open_loop, when a command exceeds a limit

modes:
  n_modes: 600                   # KL modes in the basis (controlled + uncontrolled)

controller:
  n_controlled: 500              # controlled KL modes (the paper: 300 or 500)
  profile: commissioning         # integrator | commissioning | fit_40x40_0.6 | fit_40x40_1.4 | fit_20x20 | fit_10x10 | soul_groups
  gain: 0.4                      # per-mode integrator gain (scalar for all modes)

safety:                          # the RTC's divergence guard: open the loop and flatten the mirror when, loop closed,
  residual_limit_nm: 5000.0      # [nm rms] the measured modal residual |B s| (sum over modes) exceeds this
  command_limit_nm: 10000.0      # [nm rms] or the actuator commands (rms over actuators, surface) exceed this
  trip_frames: 20                # for this many frames in a row (re-closing is an operator action)

telemetry:                       # topics only the recorder and observers read (not the loop)
  batch_frames: 50               # residual_modes, strehl, modal_measurement, modal_command, actuator_forces: N frames a message
  image_every_frames: 10         # mirror_opd and wfs_frame every N frames (0 = never); turbulence_opd goes every frame when the WFS reads it (diffractive models), every N frames with the fast model

science:
  band: H                        # H (1650 nm) | J (1250 nm) | FeII (1644 nm)
  psf_every_frames: 10           # long-exposure PSF accumulated every N frames

calibration:
  cache_dir: ""                  # "" = $SOUL_AO_CACHE, else $XDG_CACHE_HOME/soul_ao, else ~/.cache/soul_ao
  amplitude_nm: 5.0              # [nm rms OPD] push-pull amplitude of each mode (20 nm: 5% non-linear on mode 550)

disturbances:                    # what a real loop has and the ideal one lacks; every default is off (= the ideal loop, bit for bit)
  misregistration:               # the loop's actuator pattern on the pupil against the calibration's (paper Sec. 2, Fig. 13)
    shift_x_subap: 0.0           # [sub-apertures] shift of the ASM's actuator pattern along x, as the WFS sees it
    shift_y_subap: 0.0           # [sub-apertures] along y
    rotation_deg: 0.0            # [deg] rotation of the pattern about the pupil centre
  vibrations: []                 # telescope vibration lines added to the turbulence, each {mode: KL number (1 tip, 2 tilt),
                                 #   frequency_hz [Hz], amplitude_nm [nm rms OPD], damping [ratio; 0 = pure sinusoid]}
  optical_gain:                  # fast model only: the pyramid's sensitivity per mode group falls with the residual rms
    enabled: false               # calibrated on the diffractive pyramid at these levels (cached like the interaction matrix)
    residual_levels_nm: [25.0, 50.0, 100.0, 200.0, 400.0, 800.0, 1600.0]  # [nm rms OPD] levels of that calibration, open to closed loop
  daytime:                       # Table 1's daytime test: calibration source (no atmosphere in the light path),
    enabled: false               #   the ASM adds the turbulence sequence to its own commands (its stroke and force budget)
    n_modes: 0                   # KL modes of that sequence (0 = every mode of the basis)
  ncpa:                          # non-common-path aberrations: the WFS's reference slopes offset by D a (a static, seeded
    rms_nm: 0.0                  #   aberration, modes 3 on, variance shaped like the KL turbulence's) [nm rms OPD]: the loop drives the science path to it
