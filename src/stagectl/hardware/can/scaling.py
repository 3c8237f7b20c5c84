"""Encoder counts ↔ millimetres, on the host.

counts = mm × counts_per_rev × gear / lead_mm_per_rev (../shared/CAN.md). The
CiA 402 factor group (0x608F, 0x6091, 0x6092) is often absent, so the drive
works in counts and the host scales; the direction flips the sign for a drive
mounted so that it counts up while the axis moves down.
"""

from __future__ import annotations

from typing import NamedTuple

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


class AxisScale(NamedTuple):
    counts_per_mm: float  # signed: includes the direction

    @classmethod
    def of(
        cls, counts_per_rev: int, gear_ratio: float, lead_mm_per_rev: float, direction: int
    ) -> AxisScale:
        return cls(direction * counts_per_rev * gear_ratio / lead_mm_per_rev)

    def to_counts(self, position_mm: float) -> int:
        """The nearest count, clamped to INTEGER32 so a wild command cannot wrap."""
        counts = round(position_mm * self.counts_per_mm)
        return min(max(counts, INT32_MIN), INT32_MAX)

    def to_mm(self, counts: int) -> float:
        return counts / self.counts_per_mm

    @property
    def resolution_mm(self) -> float:
        return 1.0 / abs(self.counts_per_mm)
