"""Frames a recorder misses: never published (the node skipped them) or published and not recorded (lost).

A gap in a topic's frame index has two causes that mean different things. A node that falls behind
in real time skips frames: it never publishes them, and the bag is complete. A message published but
not taken (a reader queue overwritten, a dropped sample) is data loss. The DDS writer numbers its
messages (``publication_sequence_number`` in the rmw message info, one count per writer), so a gap
in frames with consecutive sequence numbers is frames never published, and a gap in sequence
numbers is messages lost. A telemetry batch holds several frames: the frames of lost messages are
counted as ``count`` of the next message each (batches are full but at the end of a run). A gap
across two writers (a restarted node) cannot be told apart and is counted as ``unattributed``.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class PublicationGaps:
    """Per topic: frames never published, frames lost (published, not recorded), and unattributed ones."""

    not_published: int = 0      #: frames the publisher skipped (not data loss)
    lost: int = 0               #: frames in messages published but not received (data loss)
    lost_messages: int = 0
    unattributed: int = 0       #: frames missing across a change of writer
    _last: dict[bytes, tuple[int, int]] = field(default_factory=dict)   #: writer -> (sequence, next frame)
    _writer: bytes | None = None

    def observe(self, writer: bytes, sequence: int, first_frame: int, count: int, step: int = 1) -> None:
        """One message of ``writer`` (its GID), numbered ``sequence``, holding ``count`` frames from
        ``first_frame`` in steps of ``step`` (a decimated image: ``step`` frames apart)."""
        step = max(int(step), 1)
        last = self._last.get(writer)
        if last is None:
            if self._writer is not None and self._writer != writer and self._last:
                previous = self._last[self._writer][1]
                self.unattributed += max((first_frame - previous) // step, 0)
        else:
            sequence_before, expected = last
            gap = max((first_frame - expected) // step, 0)
            messages = max(int(sequence) - sequence_before - 1, 0)
            lost = min(gap, messages * max(int(count), 1))
            self.lost_messages += messages
            self.lost += lost
            self.not_published += gap - lost
        end = first_frame + count * step
        if last is None or end > last[1]:
            self._last[writer] = (int(sequence), end)
        self._writer = writer

    def row(self) -> dict[str, int]:
        """The report's fields."""
        out = {"not_published": self.not_published, "lost": self.lost}
        if self.unattributed:
            out["unattributed"] = self.unattributed
        return out
