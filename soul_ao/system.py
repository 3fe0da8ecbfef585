"""The assembled SOUL system: every loop stage built from one configuration, calibration cached.

Both the in-process lock-step loop (:mod:`soul_ao.loop`) and the ROS 2 nodes build their
stages here, so that the physics is written once. Building is deterministic for a configuration.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from typing import Callable, Sequence

import numpy as np
import scipy.sparse

from soul_ao.config import SoulConfig
from soul_ao.errors import ConfigError, ShapeError
from soul_ao.physics.asm import AdaptiveSecondary, LimitReport, apply_limits
from soul_ao.physics.atmosphere import Atmosphere, TurbulentLayer
from soul_ao.physics.calibration import CalibrationCache, interaction_matrix, reconstructor
from soul_ao.physics.controller import ModalController, make_profile
from soul_ao.physics.detector import EMCCD, photons_per_frame
from soul_ao.physics.linear_wfs import LinearWFS
from soul_ao.physics.modal_basis import ModalBasis, build_kl_basis
from soul_ao.physics.optical_gain import OpticalGainModel, group_edges, measure_gains
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.pyramid import PyramidWFS
from soul_ao.physics.science import SCIENCE_BANDS_NM, ScienceCamera
from soul_ao.physics.shack_hartmann import ShackHartmannWFS
from soul_ao.physics.vibrations import VibrationSource
from soul_ao.physics.von_karman import r0_from_seeing

log = logging.getLogger(__name__)

MODAL_PUPIL_PIXELS = 80      # the KL basis is computed on this grid, then evaluated on the loop's grid


def make_pupil(config: SoulConfig) -> Pupil:
    return Pupil(config.telescope.diameter_m, config.telescope.obscuration, config.pupil_pixels)


def make_atmosphere(config: SoulConfig, pupil: Pupil) -> Atmosphere:
    atm = config.atmosphere
    layers = [TurbulentLayer(l.altitude_m, l.weight, l.wind_speed_m_s, l.wind_direction_deg) for l in atm.layers]
    return Atmosphere(pupil, seeing_arcsec=atm.seeing_arcsec, outer_scale_m=atm.outer_scale_m, layers=layers,
                      frame_time_s=config.loop.frame_time_s, seed=config.seed)


def make_asm(config: SoulConfig, pupil: Pupil, misregistered: bool = False) -> AdaptiveSecondary:
    """The ASM; ``misregistered``: its actuator pattern where the loop's WFS sees it (not where calibrated)."""
    a = config.asm
    shift = {}
    if misregistered:
        m = config.disturbances.misregistration
        subaperture_m = config.telescope.diameter_m / config.wfs.n_subapertures
        shift = {"shift_x_m": m.shift_x_subap * subaperture_m, "shift_y_m": m.shift_y_subap * subaperture_m,
                 "rotation_deg": m.rotation_deg}
    return AdaptiveSecondary(pupil, n_actuators=a.n_actuators, coupling=a.coupling,
                             stroke_limit_nm=a.stroke_limit_nm, force_limit_n=a.force_limit_n, **shift)


def make_vibrations(config: SoulConfig) -> VibrationSource | None:
    """The telescope's vibration lines of the configuration, or None if it has none."""
    lines = config.disturbances.vibrations
    if not lines:
        return None
    return VibrationSource(list(lines), config.loop.frame_time_s, config.seed)


def make_detector(config: SoulConfig) -> EMCCD:
    d, t = config.detector, config.loop.frame_time_s
    return EMCCD(read_noise_e=d.read_noise_e, excess_noise=d.excess_noise,
                 dark_e_per_pixel_frame=d.dark_e_per_pixel_s * t,
                 background_photons_per_pixel_frame=d.background_photons_per_pixel_s * t)


def make_pyramid(config: SoulConfig, pupil: Pupil) -> PyramidWFS:
    w = config.wfs
    return PyramidWFS(pupil, n_subapertures=w.n_subapertures, pupil_separation_subap=w.pupil_separation_subap,
                      detector_pixels=w.detector_pixels, modulation_lambda_over_d=w.modulation_lambda_over_d,
                      modulation_points=w.modulation_points, wavelength_nm=w.wavelength_nm)


def wfs_photons_per_frame(config: SoulConfig, pupil: Pupil, magnitude_r: float | None = None) -> float:
    """Photons reaching the WFS detector in one frame from the guide star."""
    g, w = config.guide_star, config.wfs
    return photons_per_frame(g.magnitude_r if magnitude_r is None else magnitude_r,
                             zero_point_photons_s_m2_nm=g.zero_point_photons_s_m2_nm, bandwidth_nm=w.bandwidth_nm,
                             area_m2=pupil.area_m2, throughput=w.throughput, frame_time_s=config.loop.frame_time_s)


def mirror_geometry(config: SoulConfig) -> dict:
    """What of the ASM's configuration the calibration depends on (its limits do not count)."""
    return {"n_actuators": config.asm.n_actuators, "coupling": config.asm.coupling}


def basis_description(config: SoulConfig) -> dict:
    """What the KL basis depends on (the key of its calibration-cache entry)."""
    return {"what": "kl_basis", "telescope": config.to_dict()["telescope"], "asm": mirror_geometry(config),
            "n_modes": config.modes.n_modes, "outer_scale_m": config.atmosphere.outer_scale_m,
            "modal_pupil": min(MODAL_PUPIL_PIXELS, config.pupil_pixels)}


def interaction_description(config: SoulConfig) -> dict:
    """What the interaction matrix depends on (the key of its calibration-cache entry)."""
    description = {"what": "interaction", "model": "sh" if config.wfs.model == "shack_hartmann" else "pyramid",
                   **{k: config.to_dict()[k] for k in ("telescope", "wfs")}, "asm": mirror_geometry(config),
                   "n_modes": config.modes.n_modes, "outer_scale_m": config.atmosphere.outer_scale_m,
                   "amplitude_nm": config.calibration.amplitude_nm}
    # (spatial_filter only when on: the cache keys of every other configuration stay what they were)
    description["wfs"] = {k: v for k, v in description["wfs"].items()
                          if k != "model" and (k != "spatial_filter" or v)}
    return description


def count_slopes(config: SoulConfig, pupil: Pupil) -> int:
    """Length of the slope vector of the configured WFS, from its geometry alone (no optics built)."""
    if config.wfs.model == "shack_hartmann":
        return ShackHartmannWFS(pupil, n_subapertures=config.wfs.n_subapertures).n_slopes
    return PyramidWFS.count_slopes(pupil, config.wfs.n_subapertures)


def kl_basis_arrays(config: SoulConfig, cache: CalibrationCache) -> dict[str, np.ndarray]:
    """The cached KL basis (built on an 80-pixel grid, saved, if the cache lacks a valid entry)."""
    modal_pupil = Pupil(config.telescope.diameter_m, config.telescope.obscuration,
                        min(MODAL_PUPIL_PIXELS, config.pupil_pixels))

    def build() -> dict[str, np.ndarray]:
        log.info("building the KL basis (%d modes)", config.modes.n_modes)
        modal_asm = make_asm(config, modal_pupil)
        basis = build_kl_basis(modal_asm, config.modes.n_modes, r0_m=1.0, outer_scale_m=config.atmosphere.outer_scale_m)
        return {"modes_to_commands": basis.modes_to_commands, "variance_nm2_r0_1m": basis.variance_nm2}

    n = config.modes.n_modes
    return cache.get_or_build("kl_basis", basis_description(config), build,
                              {"modes_to_commands": (config.asm.n_actuators, n), "variance_nm2_r0_1m": (n,)})


def load_basis(config: SoulConfig, asm: AdaptiveSecondary, cache: CalibrationCache,
               arrays: dict[str, np.ndarray] | None = None) -> ModalBasis:
    """KL basis for the configuration, built on an 80-pixel grid and evaluated on the loop's grid.

    On the loop's grid the modes are kept as mirror shapes (``modes_to_commands`` and the sparse
    influence functions): nothing of size pixels x modes is stored unless asked for. ``arrays``: the
    cache entry if already loaded (:func:`kl_basis_arrays`).
    """
    r0 = r0_from_seeing(config.atmosphere.seeing_arcsec)
    if arrays is None:
        arrays = kl_basis_arrays(config, cache)
    m2c = arrays["modes_to_commands"]
    opd_per_position = 2.0 * asm.influence_sparse
    variance = arrays["variance_nm2_r0_1m"] * r0 ** (-5 / 3)
    raw = ModalBasis(modes_to_commands=m2c, variance_nm2=variance, opd_per_position=opd_per_position)
    positions_gram = raw.positions_gram
    # Re-orthonormalise on the loop's grid (Cholesky keeps the modes' order and nesting): the Gram
    # matrix of the modes' OPD is M^T (H^T H / n_pix) M, with H the (sparse) OPD per position.
    gram = m2c.T @ (positions_gram @ m2c)
    lower = np.linalg.cholesky(gram)
    correction = np.linalg.inv(lower).T
    basis = ModalBasis(modes_to_commands=m2c @ correction, variance_nm2=variance,
                       opd_per_position=opd_per_position, pupil_mask=asm.pupil.mask)
    basis.__dict__["positions_gram"] = positions_gram
    return basis


def _check_wfs(config: SoulConfig) -> None:
    if config.wfs.model == "shack_hartmann" and config.wfs.pixels_per_subaperture < 4:
        raise ConfigError("wfs.pixels_per_subaperture: the geometric Shack-Hartmann needs >= 4 "
                          "phase samples per sub-aperture to show aliasing")


def noiseless_sensor(config: SoulConfig, pupil: Pupil) -> Callable[[np.ndarray], np.ndarray]:
    """The configured WFS's optics without noise, OPD map -> slopes (what the push-pull calibration uses)."""
    _check_wfs(config)
    if config.wfs.model == "shack_hartmann":
        return ShackHartmannWFS(pupil, n_subapertures=config.wfs.n_subapertures,
                                spatial_filter=config.wfs.spatial_filter).measure
    pyramid = make_pyramid(config, pupil)
    photons = wfs_photons_per_frame(config, pupil)
    return lambda opd: pyramid.measure(opd, photons)


def load_interaction(config: SoulConfig, pupil: Pupil, basis: Callable[[], ModalBasis],
                     cache: CalibrationCache) -> np.ndarray:
    """The cached interaction matrix (measured by push-pull on ``basis()``, saved, if the cache lacks it)."""
    def build() -> dict[str, np.ndarray]:
        return {"interaction": interaction_matrix(noiseless_sensor(config, pupil), basis(), pupil,
                                                  config.calibration.amplitude_nm)}

    shape = (count_slopes(config, pupil), config.modes.n_modes)
    return cache.get_or_build("interaction", interaction_description(config), build, {"interaction": shape})["interaction"]


#: Residual maps of the optical-gain calibration, and the frames between two (decorrelated) maps.
OPTICAL_GAIN_MAPS = 8
OPTICAL_GAIN_SPACING_FRAMES = 25


def bootstrap_residuals(config: SoulConfig, pupil: Pupil, basis: ModalBasis, n_maps: int, seed: int,
                        levels_nm: Sequence[float]) -> list[list[np.ndarray]]:
    """Residual OPD vectors (valid pixels, nm) at each rms level, along a loop's way from open to closed.

    ``phi(k) - c Pi phi(k - d)``: the turbulence corrected on the controlled modes by a fraction
    ``c`` of its value ``d`` frames earlier (``c = 0``: open loop; ``c = 1``: a converged loop with
    its temporal error, and the fitting error and uncontrolled modes it cannot correct). For each
    level, ``c`` in [0, 1] gives that mean rms; a level below the converged residual scales the
    converged maps down, one above the open-loop turbulence scales those up. In the daytime test the
    light path holds only the ASM's modes, so ``phi`` is projected on them.
    """
    atmosphere = make_atmosphere(dataclasses.replace(config, seed=seed), pupil)
    n_controlled, delay = config.controller.n_controlled, config.loop.delay_frames
    daytime = config.disturbances.daytime
    n_daytime = daytime.n_modes or basis.n_modes
    mask = pupil.mask
    history: list[np.ndarray] = []
    pairs = []
    for k in range(n_maps * OPTICAL_GAIN_SPACING_FRAMES):
        opd = atmosphere.step()[mask]
        if daytime.enabled:
            modes = basis.project(opd)
            modes[n_daytime:] = 0.0
            opd = basis.opd(modes)
        opd = opd - opd.mean()
        history = (history + [opd])[-(delay + 1):]
        if (k + 1) % OPTICAL_GAIN_SPACING_FRAMES == 0:
            correction = basis.project(history[0])
            correction[n_controlled:] = 0.0
            pairs.append((opd, basis.opd(correction)))
    # mean square of phi - c x over the maps: A - 2 c B + c^2 C
    a = np.mean([p @ p for p, _ in pairs]) / mask.sum()
    b = np.mean([p @ x for p, x in pairs]) / mask.sum()
    c2 = np.mean([x @ x for _, x in pairs]) / mask.sum()
    closed, opened = np.sqrt(a - 2 * b + c2), np.sqrt(a)
    residuals = []
    for level in levels_nm:
        if level <= closed:
            residuals.append([(p - x) * (level / closed) for p, x in pairs])
        elif level >= opened:
            residuals.append([p * (level / opened) for p, _ in pairs])
        else:       # the root of C c^2 - 2 B c + A - level^2 = 0 in [0, 1]
            fraction = (b - np.sqrt(max(b * b - c2 * (a - level**2), 0.0))) / c2
            residuals.append([p - fraction * x for p, x in pairs])
    return residuals


def optical_gain_description(config: SoulConfig) -> dict:
    """What the optical-gain calibration depends on (the key of its cache entry)."""
    data = config.to_dict()
    return {**interaction_description(config), "what": "optical_gain", "method": "group probes, bootstrap path, piston-free projection", "atmosphere": data["atmosphere"],
            "loop": data["loop"], "n_controlled": config.controller.n_controlled, "seed": config.seed,
            "daytime": data["disturbances"]["daytime"], "maps": OPTICAL_GAIN_MAPS,
            "spacing": OPTICAL_GAIN_SPACING_FRAMES, "groups": group_edges(config.modes.n_modes).tolist(),
            "levels_nm": list(config.disturbances.optical_gain.residual_levels_nm)}


def load_optical_gain(config: SoulConfig, pupil: Pupil, basis: ModalBasis, interaction: np.ndarray,
                      cache: CalibrationCache) -> OpticalGainModel:
    """The cached optical-gain model (measured on the diffractive pyramid if the cache lacks it)."""
    levels = config.disturbances.optical_gain.residual_levels_nm
    edges = group_edges(config.modes.n_modes)

    def build() -> dict[str, np.ndarray]:
        log.info("calibrating the optical gain on the diffractive pyramid (%d maps x %d levels)",
                 OPTICAL_GAIN_MAPS, len(levels))
        residuals = bootstrap_residuals(config, pupil, basis, OPTICAL_GAIN_MAPS, config.seed + 1000, levels)
        gains = measure_gains(noiseless_sensor(config, pupil), pupil.to_map, basis.modes_opd,
                              np.linalg.pinv(interaction), residuals, edges, seed=config.seed)
        return {"gains": gains}

    arrays = cache.get_or_build("optical_gain", optical_gain_description(config), build,
                                {"gains": (len(levels), edges.size - 1)})
    return OpticalGainModel(np.array(levels), arrays["gains"], edges)


class WavefrontSensing:
    """The configured WFS (+ detector): residual of turbulence and mirror in, slopes out.

    Models: ``pyramid`` (diffractive, EMCCD noise), ``shack_hartmann`` (geometric, noiseless), ``fast``
    (linear model of the pyramid, :class:`LinearWFS`).
    """

    def __init__(self, config: SoulConfig, pupil: Pupil, asm: AdaptiveSecondary, basis: ModalBasis,
                 interaction: np.ndarray, optical_gain: OpticalGainModel | None = None) -> None:
        """``interaction``: D of this WFS on ``basis`` (:func:`load_interaction`); ``asm``: the mirror as
        the WFS sees it (mis-registered or not); ``optical_gain``: the fast model's gain loss, or None."""
        _check_wfs(config)
        self.config, self.pupil, self.asm, self.basis = config, pupil, asm, basis
        self.optical_gain = optical_gain
        self.model = config.wfs.model
        self.detector = make_detector(config)
        self.photons = wfs_photons_per_frame(config, pupil)
        self.last_frame: np.ndarray | None = None
        if self.model == "shack_hartmann":
            self.shack_hartmann = ShackHartmannWFS(pupil, n_subapertures=config.wfs.n_subapertures,
                                                   spatial_filter=config.wfs.spatial_filter)
        else:
            self.pyramid = make_pyramid(config, pupil)
        self.interaction = interaction
        # Mirror positions -> modal coefficients of the OPD they make (exact projection), float32.
        self.misregistered = config.disturbances.misregistration.active
        self.positions_to_modes = misregistered_positions_to_modes(basis, asm) if self.misregistered \
            else basis.positions_to_modes
        if self.model == "fast":
            self.linear = LinearWFS(self.interaction, self.flat_slope_noise_std())
        ncpa = config.disturbances.ncpa.rms_nm
        #: float32 reference-slope offset D a of the non-common-path aberration a, or None.
        self.reference_offset = None if ncpa == 0 else \
            np.asarray(self.interaction @ ncpa_modes_nm(basis.variance_nm2, ncpa, config.seed), dtype=np.float32)

    @property
    def n_slopes(self) -> int:
        return self.interaction.shape[0]

    def flat_slope_noise_std(self, magnitude_r: float | None = None) -> np.ndarray:
        """Per-slope noise rms of the pyramid on a flat wavefront, eqs. (1)-(3)."""
        photons = self.photons if magnitude_r is None else wfs_photons_per_frame(self.config, self.pupil, magnitude_r)
        flat = self.pyramid.intensity(np.zeros(self.pupil.mask.shape), photons)
        return np.sqrt(self.pyramid.slope_noise_variance(flat, self.detector))

    def set_magnitude(self, magnitude_r: float) -> None:
        """A new guide-star magnitude: flux and (fast model) noise follow."""
        self.photons = wfs_photons_per_frame(self.config, self.pupil, magnitude_r)
        if self.model == "fast":
            self.linear.set_noise(self.flat_slope_noise_std(magnitude_r))

    def residual_modes(self, turbulence_modes_nm: np.ndarray, positions_nm: np.ndarray) -> np.ndarray:
        """Modal coefficients of turbulence minus mirror (float64 if the turbulence modes are float64)."""
        return turbulence_modes_nm - self.positions_to_modes @ np.asarray(positions_nm, dtype=np.float32)

    def measure(self, turbulence_opd_map_nm: np.ndarray, positions_nm: np.ndarray, rng: np.random.Generator,
                residual_modes_nm: np.ndarray | None = None) -> np.ndarray:
        """Slopes of the residual (turbulence OPD map minus the mirror's OPD).

        The fast model works on the residual's modal coefficients: pass them if already computed.
        """
        if turbulence_opd_map_nm.shape != self.pupil.mask.shape:
            raise ShapeError(f"turbulence OPD map: expected shape {self.pupil.mask.shape}, "
                             f"got {turbulence_opd_map_nm.shape}")
        if self.model == "fast":
            if residual_modes_nm is None:
                turbulence_modes = self.basis.project(turbulence_opd_map_nm[self.pupil.mask])
                residual_modes_nm = self.residual_modes(turbulence_modes, positions_nm)
            if self.optical_gain is not None:
                residual = turbulence_opd_map_nm[self.pupil.mask] - 2.0 * self.asm.surface_nm(positions_nm)
                residual_modes_nm = residual_modes_nm * self.optical_gain.mode_gains(residual.std())
            return self.linear.measure_modes(residual_modes_nm, rng)
        residual = turbulence_opd_map_nm - self.asm.opd_map_nm(positions_nm)
        if self.model == "shack_hartmann":
            return self.shack_hartmann.measure(residual)
        frame = self.pyramid.intensity(residual, self.photons)
        self.last_frame = self.detector.read(frame, rng)
        return self.pyramid.slopes(self.last_frame)


class MirrorStage:
    """The ASM as the loop sees it: commands in, limited positions out ``delay_frames`` later."""

    def __init__(self, config: SoulConfig, asm: AdaptiveSecondary) -> None:
        self.asm = asm
        self.limit_action = config.asm.limit_action
        self.stiffness_inverse = np.linalg.inv(asm.stiffness_n_per_m)
        self.opened_at_frame: int | None = None

    def apply(self, frame: int, commands_nm: np.ndarray) -> LimitReport:
        """Limit a command; with ``limit_action: open_loop`` a violation flattens the mirror instead."""
        report = apply_limits(self.asm, commands_nm, self.stiffness_inverse)
        if report.violated and self.limit_action == "open_loop":
            if self.opened_at_frame is None:
                self.opened_at_frame = frame
                log.warning("ASM limit exceeded at frame %d (%d stroke, %d force): loop opened, mirror flattened",
                            frame, report.n_stroke_clipped, report.n_force_clipped)
            zeros = np.zeros(self.asm.n_actuators)
            return LimitReport(zeros, zeros.copy(), report.n_stroke_clipped, report.n_force_clipped)
        return report


def ncpa_modes_nm(variance_nm2: np.ndarray, rms_nm: float, seed: int) -> np.ndarray:
    """A static aberration's modal coefficients (nm rms OPD): seeded, tip and tilt excluded, per-mode
    variance shaped like the KL turbulence's, scaled to ``rms_nm`` in total (an assumed spectrum)."""
    rng = np.random.default_rng([seed, 0x4E435041])
    modes = rng.standard_normal(variance_nm2.size) * np.sqrt(variance_nm2)
    modes[:2] = 0.0
    return modes * (rms_nm / np.sqrt(modes @ modes))


def misregistered_positions_to_modes(basis: ModalBasis, seen_asm: AdaptiveSecondary) -> np.ndarray:
    """float32 (n_modes, n_actuators): modal coefficients of the OPD a mis-registered mirror makes.

    The projection on the calibrated KL modes of the shape the actuators make where they really sit
    on the pupil, ``M^T (H^T H' / n_pix - h h'^T)``, H the calibrated and H' the mis-registered OPD per
    position, h and h' their pupil means per position (the piston ignored, as in ModalBasis.project).
    The part of that shape outside the modes' span is left to the fitting error (the fast model does
    not sense it; the diffractive pyramid sees the mis-registered mirror's map itself).
    """
    seen = 2.0 * seen_asm.influence_sparse
    cross = basis.opd_per_position.T @ seen
    cross = (cross.toarray() if scipy.sparse.issparse(cross) else np.asarray(cross)) / basis.n_pixels
    # the piston of the shape ignored, as in ModalBasis.project
    seen_mean = np.asarray(seen.sum(axis=0), dtype=np.float64).reshape(-1) / basis.n_pixels
    cross = cross - np.outer(basis.mean_opd_per_position, seen_mean)
    return np.ascontiguousarray(basis.modes_to_commands.T @ cross, dtype=np.float32)


def controller_gains(config: SoulConfig, n_modes: int, profile: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-mode (g, f) over ``n_modes`` of the configuration's controller profile (or ``profile``): the
    named profile at ``controller.gain``, but ``soul_groups``, which sets its own gains."""
    name = profile or config.controller.profile
    if name == "soul_groups":
        return make_profile(name, n_modes)
    return make_profile(name, n_modes, gain=config.controller.gain)


def make_controller(config: SoulConfig, basis: ModalBasis, interaction: np.ndarray) -> ModalController:
    """SOUL's RTC on the configured profile; B inverts the first n_controlled modes of D."""
    n = config.controller.n_controlled
    gain, forgetting = controller_gains(config, n)
    return ModalController(reconstructor(interaction, n), basis.modes_to_commands[:, :n], gain, forgetting,
                           delay_frames=config.loop.delay_frames)


def make_science(config: SoulConfig, pupil: Pupil) -> ScienceCamera:
    return ScienceCamera(pupil, wavelength_nm=SCIENCE_BANDS_NM[config.science.band])


class SoulSystem:
    """Every stage of the loop for one configuration, each part built on first use.

    A process that runs one stage (a node) builds only what that stage uses: the turbulence source
    the KL projection, the WFS its model and the interaction matrix, the controller the
    reconstructor and M, the ASM the stiffness. :meth:`build` loads (so validates) the cached KL
    basis and interaction matrix, or builds and saves them, so that every process of a run finds
    them there; it keeps neither.

    Attributes (built on first access): ``asm``, ``basis``, ``wfs``, ``interaction``, ``mirror``.
    """

    def __init__(self, config: SoulConfig, cache: CalibrationCache | None = None) -> None:
        self.config = config
        self.cache = cache or CalibrationCache(config.calibration.cache_dir or None)
        self.pupil = make_pupil(config)

    @classmethod
    def build(cls, config: SoulConfig, cache: CalibrationCache | None = None) -> "SoulSystem":
        """The system for ``config``, its calibration in the cache (built now if missing)."""
        system = cls(config, cache)
        system.ensure_calibrated()
        return system

    def ensure_calibrated(self) -> None:
        """Load (and so validate) the cached KL basis and interaction matrix (and optical-gain model, if
        enabled), or build and save them.

        Nothing of it is kept unless a build needed it: each part is built again, from the cache,
        when first used.
        """
        self._kl_arrays = kl_basis_arrays(self.config, self.cache)
        try:
            if "interaction" not in self.__dict__:
                interaction = load_interaction(self.config, self.pupil, lambda: self.basis, self.cache)
                if self.config.disturbances.optical_gain.enabled and "optical_gain" not in self.__dict__:
                    load_optical_gain(self.config, self.pupil, self.basis, interaction, self.cache)
        finally:
            del self._kl_arrays

    def __repr__(self) -> str:
        built = [name for name in ("asm", "basis", "wfs", "interaction", "mirror") if name in self.__dict__]
        return f"SoulSystem(wfs model {self.config.wfs.model}, built: {', '.join(built) or 'nothing'})"

    @functools.cached_property
    def asm(self) -> AdaptiveSecondary:
        return make_asm(self.config, self.pupil)

    @functools.cached_property
    def basis(self) -> ModalBasis:
        return load_basis(self.config, self.asm, self.cache, self.__dict__.get("_kl_arrays"))

    @functools.cached_property
    def seen_asm(self) -> AdaptiveSecondary:
        """The mirror as the WFS and the science camera see it: ``asm`` itself unless mis-registered."""
        if not self.config.disturbances.misregistration.active:
            return self.asm
        return make_asm(self.config, self.pupil, misregistered=True)

    @functools.cached_property
    def wfs(self) -> WavefrontSensing:
        return WavefrontSensing(self.config, self.pupil, self.seen_asm, self.basis, self.interaction,
                                self.optical_gain)

    @functools.cached_property
    def optical_gain(self) -> OpticalGainModel | None:
        """The fast model's optical-gain loss (calibrated on the diffractive pyramid, cached), or None."""
        if not self.config.disturbances.optical_gain.enabled:
            return None
        return load_optical_gain(self.config, self.pupil, self.basis, self.interaction, self.cache)

    @functools.cached_property
    def interaction(self) -> np.ndarray:
        """The interaction matrix D (the controller needs it without the WFS)."""
        return load_interaction(self.config, self.pupil, lambda: self.basis, self.cache)

    @functools.cached_property
    def mirror(self) -> MirrorStage:
        return MirrorStage(self.config, self.asm)
