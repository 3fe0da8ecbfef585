"""What a recording of the loop costs on disk: bytes per loop frame of each topic, from the system's
shapes (no ROS needed), so that ``soul-ao up --record`` can say it before the disk fills.

Each topic's float32 values per frame (a telemetry batch counts per frame; an image every
``telemetry.image_every_frames`` frames counts 1/every of its size), plus a fixed cost per message
(CDR header and layout, MCAP message record and index entry). At the SOUL scale this is ~56 kB a
frame, 56 MB per second at 1 kHz (measured on a bag of ``soul-ao sim -o``: 55.7 kB of message data
a frame, turbulence_opd 46 % of it). MCAP's zstd chunk compression saves ~19 % of such a bag
(images ~30 %: the zeros outside the pupil; the other arrays 8-10 %), at ~95 MB/s of one core.
"""

from __future__ import annotations

import re
from typing import Any

#: Bytes a message costs besides its values: CDR encapsulation, layout (two or three labelled
#: dimensions), MCAP message record header and its message-index entry (measured within 10 %).
MESSAGE_OVERHEAD_BYTES = 110


def topic_bytes_per_frame(system: Any) -> dict[str, float]:
    """Relative topic name -> bytes per loop frame in a bag of the graph's topics (every array topic
    the loop publishes; ``loop_events``, ``loop_diagnostics`` and the ROS topics are negligible)."""
    c = system.config
    n_pixels = system.pupil.n_pixels
    n_modes, n_controlled = c.modes.n_modes, c.controller.n_controlled
    n_actuators, n_slopes = c.asm.n_actuators, system.interaction.shape[0]
    batch, every = max(c.telemetry.batch_frames, 1), c.telemetry.image_every_frames
    loop = {"turbulence_opd": n_pixels ** 2, "turbulence_modes": n_modes, "slopes": n_slopes,
            "actuator_commands": n_actuators, "actuator_positions": n_actuators, "asm_limits": 3}
    telemetry = {"residual_modes": n_modes, "strehl": 2, "modal_measurement": n_controlled,
                 "modal_command": n_controlled, "actuator_forces": n_actuators}
    out = {t: 4.0 * n + MESSAGE_OVERHEAD_BYTES for t, n in loop.items()}
    out.update({t: 4.0 * n + MESSAGE_OVERHEAD_BYTES / batch for t, n in telemetry.items()})
    if every:
        images = {"mirror_opd": n_pixels ** 2}
        if c.wfs.model == "pyramid":
            images["wfs_frame"] = c.wfs.detector_pixels ** 2
        out.update({t: (4.0 * n + MESSAGE_OVERHEAD_BYTES) / every for t, n in images.items()})
    return out


def selected(topics: dict[str, float], namespace: str, include: str = "", exclude: str = "") -> dict[str, float]:
    """The topics a recorder with these ``include``/``exclude`` expressions records (``re.search`` on the
    full name ``<namespace>/<topic>``, as the recorder matches them)."""
    ns = namespace.rstrip("/")
    return {t: b for t, b in topics.items()
            if (not include or re.search(include, f"{ns}/{t}")) and not (exclude and re.search(exclude, f"{ns}/{t}"))}


def describe(topics: dict[str, float], frame_rate_hz: float) -> str:
    """``about 56 kB a frame, 56 MB per second at 1000 Hz; largest: turbulence_opd 46 %, slopes 18 %``."""
    total = sum(topics.values())
    if not total:
        return "no loop topic recorded"
    largest = sorted(topics.items(), key=lambda kv: -kv[1])[:2]
    return (f"about {total / 1e3:.0f} kB a frame, {total * frame_rate_hz / 1e6:.0f} MB per second at "
            f"{frame_rate_hz:g} Hz; largest: " + ", ".join(f"{t} {100 * b / total:.0f} %" for t, b in largest))
