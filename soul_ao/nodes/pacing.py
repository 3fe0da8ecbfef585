"""How the loop's frames are paced (no ROS here: launchers check a pacing before anything starts).

- ``lockstep``: every node waits for its inputs; the loop runs as fast as the machine allows and is
  bit-identical to the in-process loop (:class:`soul_ao.loop.LockstepLoop`).
- ``paced``: lock-step, with the turbulence source releasing frame ``k`` no earlier than ``k`` frame
  periods after the first: the loop at its rate whenever the machine can, slower (and said so) when
  it cannot, and the same bits either way. ``soul-ao up``'s default: what a user tuning the loop live
  wants, the loop at its rate and deterministic.
- ``realtime``: a timer at the rate; a node whose input comes too late skips the frame (missed) or
  uses an older mirror shape (late), as a real RTC does. The physics depends on the machine's load.
"""

from __future__ import annotations

PACING_MODES = ("lockstep", "paced", "realtime")
#: The pacing of ``soul-ao up`` and of :class:`soul_ao.nodes.graph.LoopGraph` when none is given.
DEFAULT_PACING = "paced"


def check_pacing(pacing: str) -> str:
    """``pacing`` if it is one of :data:`PACING_MODES`, else ValueError naming them."""
    if pacing not in PACING_MODES:
        raise ValueError(f"pacing must be one of {', '.join(PACING_MODES)}, got {pacing!r}")
    return pacing
