"""``--help`` of the loop node executables: parameters (type, default), topics in and out, pacing.

``ros2 run soul_ao <node> --help`` (or ``python -m soul_ao.nodes.<node> --help``) prints this and
exits 0 without initialising ROS (see :func:`soul_ao.nodes.node_process.run_node`). The defaults are those
of the built-in configuration (``config/soul.yaml``); the ``config_file`` and ``overrides``
parameters change them. docs/interface.md is the full contract; this is its summary per node.
"""

from __future__ import annotations

import sys
from typing import Any

from soul_ao.config import SoulConfig, load_config

#: Parameters every loop node declares (read-only once running): name, type, default, meaning.
COMMON_PARAMETERS: tuple[tuple[str, str, str, str], ...] = (
    ("config_file", "string", "''", "YAML file over the built-in default configuration ('' = default)"),
    ("overrides", "string[]", "unset", "configuration overrides 'key=value', e.g. ['seed=3']"),
    ("pacing", "string", "lockstep", "lockstep | paced (lock-step at the rate) | realtime"),
    ("max_frames", "int", "0", "stop after this many frames (0 = run forever)"),
    ("rt_priority", "int", "0", "SCHED_FIFO priority 1-99 of every thread of the process (0 = normal scheduling)"),
    ("cpus", "string", "''", "CPUs to pin the process to, e.g. '1' or '0-1' ('' = any)"),
    ("wait_for_recorder", "bool", "false", "hold the first frame until the recorder reads every recorded topic "
     "this node publishes (at most 20 s); the source holds frame 0 until it reads every topic of the loop, "
     "saying what it waits for every 5 s"),
    ("recorded_topics", "string[]", "every array topic", "the topics wait_for_recorder waits for"),
)


def _fmt(values: Any) -> str:
    """A default for the table: a per-mode array is summarised."""
    if isinstance(values, (list, tuple)):
        if len(values) > 4 and len(set(values)) == 1:
            return f"[{values[0]:g}] x {len(values)}"
        if len(values) > 4:
            return f"[{values[0]:g}, {values[1]:g}, ..., {values[-1]:g}] ({len(values)} values)"
        return "[" + ", ".join(f"{v:g}" for v in values) + "]"
    if isinstance(values, bool):
        return str(values).lower()
    if isinstance(values, float):
        return f"{values:g}"
    return str(values)


def _turbulence_source(c: SoulConfig) -> dict[str, Any]:
    n, m, a = c.pupil_pixels, c.modes.n_modes, c.asm.n_actuators
    return {
        "parameters": [
            ("seeing_arcsec", "double", _fmt(c.atmosphere.seeing_arcsec), "seeing FWHM at 500 nm [arcsec] (live)"),
            ("wind_speed_m_s", "double[]", _fmt([l.wind_speed_m_s for l in c.atmosphere.layers]),
             "wind speed per layer [m/s] (live)"),
            ("wind_direction_deg", "double[]", _fmt([l.wind_direction_deg for l in c.atmosphere.layers]),
             "wind direction per layer [deg] (live)"),
            ("wait_for_subscribers", "int", "1", "hold frame 0 until turbulence_opd or turbulence_modes has this "
             "many subscribers (the WFS + observers; read at start)"),
        ],
        "inputs": [("actuator_positions", f"({a},) actuators", "lockstep: frame k is published once positions of "
                    "frame k were seen")],
        "outputs": [("turbulence_opd", f"({n}, {n}) rows, columns", "nm OPD, 0 outside the pupil, every frame "
                     f"(fast model, mirror registered: every {c.telemetry.image_every_frames} frames)"),
                    ("turbulence_modes", f"({m},) modes", "nm rms OPD per KL mode, every frame"),
                    ("turbulence_variance", "(1,) values", "nm^2: variance of the OPD over the pupil, piston "
                     "removed, every frame")],
    }


def _wfs_camera(c: SoulConfig) -> dict[str, Any]:
    n, m, a = c.pupil_pixels, c.modes.n_modes, c.asm.n_actuators
    outputs = [("slopes", "(n_slopes,) slopes", "every frame k: the residual turbulence(k) - mirror(k)"),
               ("residual_modes", f"batch x ({m},) modes", "nm rms OPD, turbulence - mirror (true residual)"),
               ("strehl", "batch x (2,) values", "[Marechal SR of the full residual at science.band, residual rms nm]")]
    if c.wfs.model == "pyramid":
        outputs.append(("wfs_frame", f"({c.wfs.detector_pixels}, {c.wfs.detector_pixels}) rows, columns",
                        f"photo-electrons, every {c.telemetry.image_every_frames} frames"))
    return {
        "parameters": [
            ("magnitude_r", "double", _fmt(c.guide_star.magnitude_r), "guide-star R magnitude [mag] (live)"),
            ("read_noise_e", "double", _fmt(c.detector.read_noise_e), "detector read noise [e- rms] (live)"),
            ("excess_noise", "bool", _fmt(c.detector.excess_noise), "EMCCD excess noise on (live)"),
        ],
        "inputs": [("turbulence_opd", f"({n}, {n}) rows, columns", "frame k (not read by the fast model with "
                    "the mirror registered)"),
                   ("turbulence_modes", f"({m},) modes", "frame k"),
                   ("turbulence_variance", "(1,) values", "frame k"),
                   ("actuator_positions", f"({a},) actuators", "frame k: the shape held during frame k")],
        "outputs": outputs,
    }


def _controller(c: SoulConfig) -> dict[str, Any]:
    from soul_ao.physics.controller import PROFILES, make_profile

    n, a = c.controller.n_controlled, c.asm.n_actuators
    kw = {} if c.controller.profile == "soul_groups" else {"gain": c.controller.gain}
    g, f = make_profile(c.controller.profile, n, **kw)
    return {
        "parameters": [
            ("gain", "double[]", _fmt(g.tolist()), f"per-mode integrator gain g ({n} values, live)"),
            ("forgetting_factor", "double[]", _fmt(f.tolist()), "per-mode forgetting factor f in (0, 1] (live)"),
            ("gain_scale", "double", "1", "global factor on every gain (live)"),
            ("loop_closed", "bool", "true", "close/open the loop; opening zeroes m (live)"),
            ("n_controlled", "int", str(n), "modes 0..n-1 controlled (live)"),
            ("reset", "bool", "false", "true: zero the integrators at the next frame (live)"),
            ("profile", "string", c.controller.profile, f"{' | '.join(PROFILES)} or a YAML file (live)"),
            ("allow_unstable", "bool", "false", "accept gains beyond the stability limit (live)"),
        ],
        "inputs": [("slopes", "(n_slopes,) slopes", "frame k"),
                   ("asm_limits", "(3,) values", "verdict on command k-1; lockstep: frame k waits for it "
                    "(never for frame k's own)")],
        "outputs": [("actuator_commands", f"({a},) actuators", "nm surface, c = M m, under frame k (applied from k + d)"),
                    ("modal_measurement", f"batch x ({n},) modes", "B s, nm rms OPD"),
                    ("modal_command", f"batch x ({n},) modes", "m, nm rms OPD")],
    }


def _asm(c: SoulConfig) -> dict[str, Any]:
    n, a, d = c.pupil_pixels, c.asm.n_actuators, c.loop.delay_frames
    return {
        "parameters": [
            ("stroke_limit_nm", "double", _fmt(c.asm.stroke_limit_nm), "actuator stroke limit [nm surface] (live)"),
            ("force_limit_n", "double", _fmt(c.asm.force_limit_n), "actuator force limit [N] (live)"),
            ("limit_action", "string", c.asm.limit_action, "clip | open_loop (live)"),
            ("mirror_opd_every", "int", str(c.telemetry.image_every_frames),
             "publish mirror_opd every N frames, 0 = never (live)"),
        ],
        "inputs": [("actuator_commands", f"({a},) actuators", "frame k")],
        "outputs": [("actuator_positions", f"({a},) actuators", f"nm surface, under frame k + {d}; flat frames "
                     f"0..{d - 1} at start"),
                    ("asm_limits", "(3,) values", "under frame k: [stroke-clipped, force-clipped, loop opened 0/1]"),
                    ("actuator_forces", f"batch x ({a},) actuators", f"N, under frame k + {d}"),
                    ("mirror_opd", f"({n}, {n}) rows, columns", "nm OPD the WFS sees (2 x surface), under frame "
                     f"k + {d}, every mirror_opd_every frames")],
    }


SPECS = {"turbulence_source": _turbulence_source, "wfs_camera": _wfs_camera, "controller": _controller,
         "asm": _asm}


def node_spec(name: str, config: SoulConfig | None = None) -> dict[str, Any]:
    """Parameters (name, type, default, meaning) and topics (name, shape, meaning) of a loop node."""
    return SPECS[name](config or load_config())


def node_help(node_class: type) -> str:
    """The ``--help`` text of a loop node class (its module's docstring, parameters and topics)."""
    name = node_class.NODE_NAME
    config = load_config()
    spec = node_spec(name, config)
    module_doc = (sys.modules[node_class.__module__].__doc__ or "").strip()
    lines = [f"usage: ros2 run soul_ao {name} [--ros-args [-r __ns:=NS] [-r __node:=NAME] [-p NAME:=VALUE] "
             "[--params-file FILE]]",
             f"       python -m soul_ao.nodes.{name} [--ros-args ...]", "",
             module_doc, "",
             f"Node: /soul/{name} (namespace /soul unless remapped with -r __ns:=NS). Defaults below are "
             "those of the built-in configuration; config_file and overrides change them.",
             f"Telemetry topics ('batch') carry telemetry.batch_frames = {config.telemetry.batch_frames} frames "
             "per message. Full contract: docs/interface.md.", "", "Parameters:"]
    rows = [*COMMON_PARAMETERS, *spec["parameters"]]
    width = max(len(r[0]) for r in rows)
    for pname, ptype, default, meaning in rows:
        lines.append(f"  {pname:<{width}}  {ptype:<9} default {default}: {meaning}")
    for title, key in (("Subscribes", "inputs"), ("Publishes", "outputs")):
        lines += ["", f"{title} (std_msgs/Float32MultiArray, dim[0] label frame=<k>; reliable, keep-last 100, "
                  "transient-local):"]
        for topic, shape, meaning in spec[key]:
            lines.append(f"  {topic:<19} {shape}: {meaning}")
    lines += ["", "Also publishes loop_events and loop_diagnostics (std_msgs/String, one JSON object each)."]
    return "\n".join(lines)
