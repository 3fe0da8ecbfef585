"""The soul_ao configuration: typed sections loaded from YAML, validated on load.

The built-in default is ``config/soul.yaml`` (SOUL at the LBT). A second YAML file and ``key=value``
overrides (dotted keys, YAML values: ``atmosphere.seeing_arcsec=1.0``) are merged over it. Loading
refuses an unknown key, a wrong type or an impossible value with a :class:`ConfigError` that names the
key and the reason.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence, get_args, get_origin, get_type_hints

import yaml

from soul_ao.errors import ConfigError
from soul_ao.physics.vibrations import VibrationLine



def default_config_path() -> Path:
    """The built-in ``config/soul.yaml``: in the source tree, else installed under ``share/soul_ao/``.

    A source or editable install reads the repository's file; a wheel or a ``colcon build`` installs
    it as ``<prefix>/share/soul_ao/config/soul.yaml``, ``<prefix>`` being four levels above this
    module (``<prefix>/lib/pythonX.Y/site-packages/soul_ao/config.py``).
    """
    here = Path(__file__).resolve()
    candidates = [here.parent.parent / "config" / "soul.yaml"]
    if len(here.parents) > 4:
        candidates.append(here.parents[4] / "share" / "soul_ao" / "config" / "soul.yaml")
    for path in candidates:
        if path.is_file():
            return path
    raise ConfigError(f"built-in configuration not found (looked in {', '.join(map(str, candidates))}); "
                      "reinstall soul_ao")
WFS_MODELS = ("pyramid", "shack_hartmann", "fast")
LIMIT_ACTIONS = ("clip", "open_loop")
SCIENCE_BANDS = ("H", "J", "FeII")
PROFILES = ("integrator", "commissioning", "fit_40x40_0.6", "fit_40x40_1.4", "fit_20x20", "fit_10x10", "soul_groups")


@dataclass(frozen=True)
class LoopConfig:
    frame_rate_hz: float = 1000.0
    delay_frames: int = 2

    def check(self) -> None:
        _require(self.frame_rate_hz > 0, "loop.frame_rate_hz", "must be > 0 Hz")
        _require(self.delay_frames >= 1, "loop.delay_frames", "must be >= 1 frame (the WFS read-out alone takes one)")

    @property
    def frame_time_s(self) -> float:
        return 1.0 / self.frame_rate_hz


@dataclass(frozen=True)
class TelescopeConfig:
    diameter_m: float = 8.222
    obscuration: float = 0.111

    def check(self) -> None:
        _require(self.diameter_m > 0, "telescope.diameter_m", "must be > 0 m")
        _require(0 <= self.obscuration < 1, "telescope.obscuration", "must be in [0, 1)")


@dataclass(frozen=True)
class LayerConfig:
    altitude_m: float
    weight: float
    wind_speed_m_s: float
    wind_direction_deg: float

    def check(self) -> None:
        _require(self.altitude_m >= 0, "atmosphere.layers[].altitude_m", "must be >= 0 m")
        _require(self.weight > 0, "atmosphere.layers[].weight", "must be > 0")
        _require(self.wind_speed_m_s >= 0, "atmosphere.layers[].wind_speed_m_s", "must be >= 0 m/s")


@dataclass(frozen=True)
class AtmosphereConfig:
    seeing_arcsec: float = 0.8
    outer_scale_m: float = 40.0
    layers: tuple[LayerConfig, ...] = ()

    def check(self) -> None:
        _require(self.seeing_arcsec > 0, "atmosphere.seeing_arcsec", "must be > 0 arcsec")
        _require(self.outer_scale_m > 0, "atmosphere.outer_scale_m", "must be > 0 m")
        _require(len(self.layers) >= 1, "atmosphere.layers", "needs at least one layer")
        total = sum(layer.weight for layer in self.layers)
        _require(abs(total - 1) < 1e-6, "atmosphere.layers", f"weights must sum to 1, they sum to {total:.6g}")


@dataclass(frozen=True)
class GuideStarConfig:
    magnitude_r: float = 9.0
    zero_point_photons_s_m2_nm: float = 7.0e7

    def check(self) -> None:
        _require(-5 <= self.magnitude_r <= 25, "guide_star.magnitude_r", "must be in [-5, 25] mag")
        _require(self.zero_point_photons_s_m2_nm > 0, "guide_star.zero_point_photons_s_m2_nm", "must be > 0")


@dataclass(frozen=True)
class WfsConfig:
    model: str = "fast"
    n_subapertures: int = 40
    pixels_per_subaperture: int = 2
    pupil_separation_subap: int = 48
    detector_pixels: int = 120
    modulation_lambda_over_d: float = 3.0
    modulation_points: int = 20
    wavelength_nm: float = 750.0
    bandwidth_nm: float = 300.0
    throughput: float = 0.32
    spatial_filter: bool = False

    def check(self) -> None:
        _require(self.model in WFS_MODELS, "wfs.model", f"must be one of {', '.join(WFS_MODELS)}")
        _require(not self.spatial_filter or self.model == "shack_hartmann", "wfs.spatial_filter",
                 "is a Shack-Hartmann stop: only with wfs.model shack_hartmann")
        _require(self.n_subapertures >= 4, "wfs.n_subapertures", "must be >= 4")
        _require(self.pixels_per_subaperture >= 1, "wfs.pixels_per_subaperture", "must be >= 1")
        _require(self.pupil_separation_subap > self.n_subapertures, "wfs.pupil_separation_subap",
                 "must exceed n_subapertures, or the pyramid's pupil images overlap")
        _require(self.detector_pixels >= 2 * self.pupil_separation_subap - self.n_subapertures + 0,
                 "wfs.detector_pixels", "too small to hold the four pupil images")
        _require(self.modulation_lambda_over_d >= 0, "wfs.modulation_lambda_over_d", "must be >= 0")
        _require(self.modulation_points >= 1, "wfs.modulation_points", "must be >= 1")
        _require(self.modulation_lambda_over_d == 0 or self.modulation_points >= 2 * math.pi * self.modulation_lambda_over_d,
                 "wfs.modulation_points", "must be >= 2 pi x modulation radius to sample the circle")
        _require(self.wavelength_nm > 0, "wfs.wavelength_nm", "must be > 0 nm")
        _require(self.bandwidth_nm > 0, "wfs.bandwidth_nm", "must be > 0 nm")
        _require(0 < self.throughput <= 1, "wfs.throughput", "must be in (0, 1]")


@dataclass(frozen=True)
class DetectorConfig:
    read_noise_e: float = 0.5
    excess_noise: bool = True
    dark_e_per_pixel_s: float = 0.0
    background_photons_per_pixel_s: float = 0.0

    def check(self) -> None:
        _require(self.read_noise_e >= 0, "detector.read_noise_e", "must be >= 0 e-")
        _require(self.dark_e_per_pixel_s >= 0, "detector.dark_e_per_pixel_s", "must be >= 0")
        _require(self.background_photons_per_pixel_s >= 0, "detector.background_photons_per_pixel_s", "must be >= 0")


@dataclass(frozen=True)
class AsmConfig:
    n_actuators: int = 672
    coupling: float = 0.15
    stroke_limit_nm: float = 30000.0
    force_limit_n: float = 1.0
    limit_action: str = "clip"

    def check(self) -> None:
        _require(self.n_actuators >= 16, "asm.n_actuators", "must be >= 16")
        _require(0 < self.coupling < 1, "asm.coupling", "must be in (0, 1)")
        _require(self.stroke_limit_nm > 0, "asm.stroke_limit_nm", "must be > 0 nm")
        _require(self.force_limit_n > 0, "asm.force_limit_n", "must be > 0 N")
        _require(self.limit_action in LIMIT_ACTIONS, "asm.limit_action", f"must be one of {', '.join(LIMIT_ACTIONS)}")


@dataclass(frozen=True)
class ModesConfig:
    n_modes: int = 600

    def check(self) -> None:
        _require(self.n_modes >= 2, "modes.n_modes", "must be >= 2")


@dataclass(frozen=True)
class ControllerConfig:
    n_controlled: int = 500
    profile: str = "commissioning"
    gain: float = 0.4

    def check(self) -> None:
        _require(self.n_controlled >= 1, "controller.n_controlled", "must be >= 1")
        _require(self.profile in PROFILES, "controller.profile", f"must be one of {', '.join(PROFILES)}")
        _require(self.gain >= 0, "controller.gain", "must be >= 0")


@dataclass(frozen=True)
class SafetyConfig:
    """The RTC's divergence guard (:mod:`soul_ao.physics.safety`): limits on the closed loop."""

    residual_limit_nm: float = 5000.0
    command_limit_nm: float = 10000.0
    trip_frames: int = 20

    def check(self) -> None:
        _require(self.residual_limit_nm > 0, "safety.residual_limit_nm", "must be > 0 nm")
        _require(self.command_limit_nm > 0, "safety.command_limit_nm", "must be > 0 nm")
        _require(self.trip_frames >= 1, "safety.trip_frames", "must be >= 1")


@dataclass(frozen=True)
class TelemetryConfig:
    """How the nodes publish what only the recorder and observers read (see soul_ao.nodes.base)."""

    batch_frames: int = 50
    image_every_frames: int = 10

    def check(self) -> None:
        _require(self.batch_frames >= 1, "telemetry.batch_frames", "must be >= 1")
        _require(self.image_every_frames >= 0, "telemetry.image_every_frames", "must be >= 0 (0 = never)")


@dataclass(frozen=True)
class ScienceConfig:
    band: str = "H"
    psf_every_frames: int = 10

    def check(self) -> None:
        _require(self.band in SCIENCE_BANDS, "science.band", f"must be one of {', '.join(SCIENCE_BANDS)}")
        _require(self.psf_every_frames >= 1, "science.psf_every_frames", "must be >= 1")


@dataclass(frozen=True)
class CalibrationConfig:
    cache_dir: str = ""
    amplitude_nm: float = 5.0

    def check(self) -> None:
        _require(self.amplitude_nm > 0, "calibration.amplitude_nm", "must be > 0 nm")


@dataclass(frozen=True)
class MisregistrationConfig:
    """The loop's actuator pattern on the pupil against the calibration's (paper Sec. 2 and Fig. 13)."""

    shift_x_subap: float = 0.0
    shift_y_subap: float = 0.0
    rotation_deg: float = 0.0

    def check(self) -> None:
        for name in ("shift_x_subap", "shift_y_subap"):
            _require(abs(getattr(self, name)) <= 10, f"disturbances.misregistration.{name}",
                     "must be within +-10 sub-apertures (beyond, the mirror no longer covers the pupil)")
        _require(abs(self.rotation_deg) <= 45, "disturbances.misregistration.rotation_deg", "must be within +-45 deg")

    @property
    def active(self) -> bool:
        return bool(self.shift_x_subap or self.shift_y_subap or self.rotation_deg)


@dataclass(frozen=True)
class OpticalGainConfig:
    """The pyramid's per-mode sensitivity falling with the residual, in the fast model."""

    enabled: bool = False
    residual_levels_nm: tuple[float, ...] = (25.0, 50.0, 100.0, 200.0, 400.0, 800.0, 1600.0)

    def check(self) -> None:
        levels = self.residual_levels_nm
        _require(len(levels) >= 1, "disturbances.optical_gain.residual_levels_nm", "needs at least one level")
        _require(all(v > 0 for v in levels) and list(levels) == sorted(set(levels)),
                 "disturbances.optical_gain.residual_levels_nm", "must be > 0 nm and strictly increasing")


@dataclass(frozen=True)
class DaytimeConfig:
    """Table 1's daytime test: calibration source, the ASM adds the turbulence to its own commands."""

    enabled: bool = False
    n_modes: int = 0

    def check(self) -> None:
        _require(self.n_modes >= 0, "disturbances.daytime.n_modes", "must be >= 0 (0 = every mode of the basis)")


@dataclass(frozen=True)
class NcpaConfig:
    """Non-common-path aberrations: a static per-mode offset of the WFS's reference slopes."""

    rms_nm: float = 0.0

    def check(self) -> None:
        _require(0 <= self.rms_nm <= 2000, "disturbances.ncpa.rms_nm", "must be in [0, 2000] nm rms")


@dataclass(frozen=True)
class DisturbancesConfig:
    """What a real loop has that the ideal one lacks; every default is off (the ideal loop, bit for bit)."""

    misregistration: MisregistrationConfig = field(default_factory=MisregistrationConfig)
    vibrations: tuple[VibrationLine, ...] = ()    #: checked as they are made (VibrationLine)
    optical_gain: OpticalGainConfig = field(default_factory=OpticalGainConfig)
    daytime: DaytimeConfig = field(default_factory=DaytimeConfig)
    ncpa: NcpaConfig = field(default_factory=NcpaConfig)

    def check(self) -> None:
        self.misregistration.check()
        self.ncpa.check()
        self.optical_gain.check()
        self.daytime.check()


@dataclass(frozen=True)
class SoulConfig:
    """The whole configuration of one emulated AO system."""

    seed: int = 1
    loop: LoopConfig = field(default_factory=LoopConfig)
    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    guide_star: GuideStarConfig = field(default_factory=GuideStarConfig)
    wfs: WfsConfig = field(default_factory=WfsConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    asm: AsmConfig = field(default_factory=AsmConfig)
    modes: ModesConfig = field(default_factory=ModesConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    science: ScienceConfig = field(default_factory=ScienceConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    disturbances: DisturbancesConfig = field(default_factory=DisturbancesConfig)

    def check(self) -> None:
        _require(self.seed >= 0, "seed", "must be >= 0")
        for section in dataclasses.fields(self):
            value = getattr(self, section.name)
            if dataclasses.is_dataclass(value):
                value.check()
        _require(self.modes.n_modes < self.asm.n_actuators, "modes.n_modes",
                 f"must be < asm.n_actuators ({self.asm.n_actuators}): the mirror makes no more modes (piston excluded)")
        _require(self.controller.n_controlled <= self.modes.n_modes, "controller.n_controlled",
                 f"must be <= modes.n_modes ({self.modes.n_modes})")
        for layer in self.atmosphere.layers:
            layer.check()
        n_modes, nyquist = self.modes.n_modes, self.loop.frame_rate_hz / 2
        for line in self.disturbances.vibrations:
            _require(line.mode <= n_modes, "disturbances.vibrations[].mode", f"must be <= modes.n_modes ({n_modes})")
            _require(line.frequency_hz < nyquist, "disturbances.vibrations[].frequency_hz",
                     f"must be below the loop's Nyquist frequency ({nyquist:g} Hz)")
        _require(not self.disturbances.optical_gain.enabled or self.wfs.model == "fast",
                 "disturbances.optical_gain.enabled", "applies to the fast WFS model only (the diffractive "
                 "pyramid loses optical gain by itself)")
        _require(self.disturbances.daytime.n_modes <= n_modes, "disturbances.daytime.n_modes",
                 f"must be <= modes.n_modes ({n_modes})")

    @property
    def pupil_pixels(self) -> int:
        """Phase samples across the pupil."""
        return self.wfs.n_subapertures * self.wfs.pixels_per_subaperture

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def digest(self, *sections: str) -> str:
        """A stable hash of the named sections (all if none), used to key calibration caches."""
        data = self.to_dict()
        if sections:
            data = {name: data[name] for name in sections}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _require(condition: bool, key: str, reason: str) -> None:
    if not condition:
        raise ConfigError(f"{key}: {reason}")


def _convert(value: Any, hint: Any, key: str) -> Any:
    """Convert a YAML value to the type ``hint``, or raise ConfigError naming ``key``."""
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, key)
    origin = get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {type(value).__name__}")
        item_hint = get_args(hint)[0]
        return tuple(_convert(item, item_hint, f"{key}[{i}]") for i, item in enumerate(value))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {hint}")  # pragma: no cover - schema error


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in known:
            where = f"{prefix}.{key}" if prefix else str(key)
            raise ConfigError(f"{where}: unknown key (known keys: {', '.join(sorted(known))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            where = f"{prefix}.{f.name}" if prefix else f.name
            kwargs[f.name] = _convert(data[f.name], hints[f.name], where)
    try:
        return cls(**kwargs)
    except (TypeError, ConfigError) as err:         # ConfigError: a value type that checks itself (VibrationLine)
        raise ConfigError(f"{prefix or 'config'}: {err}") from err


def _merge(base: dict, update: Mapping, prefix: str = "") -> dict:
    merged = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value, f"{prefix}{key}.")
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _read_yaml(path: Path) -> dict:
    try:
        text = Path(path).read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read configuration ({err.strerror})") from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({err})") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def parse_override(text: str) -> dict:
    """Turn ``a.b=value`` (value in YAML syntax) into ``{"a": {"b": value}}``."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value, e.g. atmosphere.seeing_arcsec=1.0")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError(f"override {text!r}: empty key")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as err:
        raise ConfigError(f"override {text!r}: value is not valid YAML ({err})") from err
    for part in reversed(parts):
        value = {part: value}
    return value


def load_config(path: str | Path | None = None, overrides: Sequence[str] | Sequence[Mapping] = ()) -> SoulConfig:
    """Load the default configuration, merge ``path`` and ``overrides`` over it, validate it.

    Args:
        path: a YAML file of keys to change (a partial configuration), or None.
        overrides: ``"key.sub=value"`` strings or nested mappings, applied in order.
    Raises:
        ConfigError: naming the key and the reason.
    """
    data = _read_yaml(default_config_path())
    if path is not None:
        data = _merge(data, _read_yaml(Path(path)))
    for override in overrides:
        data = _merge(data, parse_override(override) if isinstance(override, str) else override)
    config = _build(SoulConfig, data, "")
    config.check()
    return config
