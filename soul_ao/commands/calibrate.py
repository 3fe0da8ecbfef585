"""``soul-ao calibrate``: build (or check) the cached KL basis and interaction matrix; export them.

``--export DIR`` writes the matrices of the configuration given (the same ``--config``/``--set`` as
``soul-ao up``: the nodes build exactly these from that configuration) in a documented form that
needs no soul_ao to read (docs/interface.md, "Calibration export"):

- ``DIR/calibration.npz``: float64 arrays ``D`` (interaction matrix), ``B`` (reconstructor), ``M``
  (modes to commands, the controlled modes), ``gain`` and ``forgetting_factor`` (the configured
  controller profile);
- ``DIR/manifest.yaml``: shapes, units and sign conventions of each array, the configuration digest
  and its main keys, the cache files the arrays come from;
- ``DIR/configuration.yaml``: the whole configuration, loadable with ``--config``.
"""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from soul_ao.commands.common import add_config_arguments, config_from_args

HELP = "build the calibration (KL basis, interaction matrix) into the cache; --export DIR writes D, B, M"

EXPORT_FORMAT = "soul_ao-calibration-export"
EXPORT_VERSION = 1
ARRAYS_FILE = "calibration.npz"
MANIFEST_FILE = "manifest.yaml"
CONFIGURATION_FILE = "configuration.yaml"

#: The sign and unit conventions the exported arrays follow (also written into the manifest).
CONVENTIONS = {
    "modal_coefficients": "nm rms of OPD (optical path difference, = 2 x mirror surface) per KL mode; the modes "
                          "are orthonormal over the valid pupil pixels (unit rms), piston excluded",
    "actuator_commands": "nm of mirror surface per actuator (positive = the surface moves towards positive "
                         "positions; the OPD it makes is +2 x surface)",
    "residual": "residual OPD = turbulence OPD - mirror OPD; residual_modes(k) = turbulence_modes(k) - (modal "
                "coefficients of the mirror OPD of positions(k)), positions(k) = the (limited) command of frame k - d "
                "(flat for k < d); with M as exported a command c = M m makes modal coefficients m",
    "slopes": "s = D a (+ noise) for a residual with modal coefficients a, in the linear range of the WFS",
    "controller": "m(k) = f m(k-1) + g (B s(k)); c(k) = M m(k); publish c(k) under frame k, the ASM applies it "
                  "from frame k + d: the controller must not delay it itself",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--export", metavar="DIR", help="write D, B, M (.npz), manifest.yaml and configuration.yaml "
                        "of this configuration into DIR (see docs/interface.md)")


def _plain(value: Any) -> Any:
    """``value`` as plain YAML types (tuples become lists)."""
    return json.loads(json.dumps(value))


def export_calibration(system: Any, directory: str | Path) -> Path:
    """Write the calibration of ``system`` (a :class:`soul_ao.system.SoulSystem`) into ``directory``.

    The arrays are those the built-in controller uses (:func:`soul_ao.system.make_controller`):
    ``B = pinv(D[:, :N])`` (rcond 1e-3) and ``M = modes_to_commands[:, :N]`` with
    ``N = controller.n_controlled``; the controller casts B and M to float32 for its MVMs.
    Returns the manifest's path.
    """
    from soul_ao import __version__
    from soul_ao.physics.calibration import reconstructor
    from soul_ao.physics.controller import make_profile

    config = system.config
    n = config.controller.n_controlled
    interaction = np.asarray(system.wfs.interaction, dtype=np.float64)
    b = reconstructor(interaction, n)
    m = np.ascontiguousarray(system.basis.modes_to_commands[:, :n], dtype=np.float64)
    kw = {} if config.controller.profile == "soul_groups" else {"gain": config.controller.gain}
    gain, forgetting = make_profile(config.controller.profile, n, **kw)
    arrays = {"D": interaction, "B": b, "M": m, "gain": gain, "forgetting_factor": forgetting}
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / ARRAYS_FILE, **arrays)
    describe = {
        "D": ("interaction matrix: slopes per nm rms of OPD of each KL mode, push-pull of "
              f"+-{config.calibration.amplitude_nm:g} nm rms", "slopes / nm OPD", ("n_slopes", "n_modes")),
        "B": ("reconstructor pinv(D[:, :n_controlled]) (rcond 1e-3): slopes -> modal measurement B s", "nm OPD / slope",
              ("n_controlled", "n_slopes")),
        "M": ("modes to commands, the controlled modes: modal command m -> actuator command c = M m",
              "nm surface / nm OPD", ("n_actuators", "n_controlled")),
        "gain": (f"per-mode integrator gain g of profile {config.controller.profile}", "1", ("n_controlled",)),
        "forgetting_factor": (f"per-mode forgetting factor f of profile {config.controller.profile}", "1",
                              ("n_controlled",)),
    }
    manifest = {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "soul_ao_version": __version__,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "configuration_digest": config.digest(),
        "configuration_file": CONFIGURATION_FILE,
        "keys": {
            "seed": config.seed,
            "loop.frame_rate_hz": config.loop.frame_rate_hz,
            "loop.delay_frames": config.loop.delay_frames,
            "wfs.model": config.wfs.model,
            "wfs.n_subapertures": config.wfs.n_subapertures,
            "modes.n_modes": config.modes.n_modes,
            "controller.n_controlled": n,
            "controller.profile": config.controller.profile,
            "controller.gain": config.controller.gain,
            "asm.n_actuators": config.asm.n_actuators,
            "n_slopes": int(interaction.shape[0]),
        },
        "cache_files": {name: str(path) for name, path in sorted(system.cache.used.items())},
        "arrays_file": ARRAYS_FILE,
        "arrays": {name: {"shape": list(arrays[name].shape), "axes": list(axes), "dtype": "float64",
                          "units": units, "meaning": meaning}
                   for name, (meaning, units, axes) in describe.items()},
        "conventions": CONVENTIONS,
        "built_in_controller": "casts B and M to float32; B s is a float32 product, m is float64, c = M (float32 m) "
                               "in float32",
    }
    (out / CONFIGURATION_FILE).write_text(
        "# The configuration of this calibration export (soul-ao calibrate --export); load it with --config.\n"
        + yaml.safe_dump(_plain(config.to_dict()), sort_keys=False))
    path = out / MANIFEST_FILE
    path.write_text(yaml.safe_dump(_plain(manifest), sort_keys=False, width=100))
    return path


def main(args: argparse.Namespace) -> int:
    from soul_ao.system import SoulSystem

    system = SoulSystem.build(config_from_args(args))
    print(f"calibration ready in {system.cache.directory}: {system.basis.n_modes} KL modes, "
          f"interaction matrix {system.wfs.interaction.shape[0]} slopes x {system.wfs.interaction.shape[1]} modes")
    if args.export:
        manifest = export_calibration(system, args.export)
        print(f"exported D, B, M of configuration {system.config.digest()} to {manifest.parent} "
              f"({ARRAYS_FILE}, {MANIFEST_FILE}, {CONFIGURATION_FILE})")
    return 0
