"""Bus load of one control cycle, from the frames it sends and the bitrate.

A CAN 2.0A data frame with n data bytes is 47 + 8n bits before stuffing, of
which 34 + 8n (SOF to CRC) are subject to stuffing: at worst one stuff bit per
four bits after the first, floor((34 + 8n − 1) / 4). The 3-bit interframe
space is included in the 47. So 0 bytes = 55 bits, 6 = 115, 8 = 135
(../shared/CAN.md). Worst case is the honest budget: stuffing depends on the
payload, and a budget that holds only for lucky payloads does not hold.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple


def frame_bits(data_bytes: int) -> int:
    """Bits on the wire of one 11-bit-ID data frame, worst-case stuffing, IFS included."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0–8 data bytes, not {data_bytes}")
    return 47 + 8 * data_bytes + (34 + 8 * data_bytes - 1) // 4


class Frame(NamedTuple):
    name: str
    data_bytes: int
    per_cycle: float = 1.0  # frames per control cycle (heartbeats are fractions)


class BusLoad(NamedTuple):
    bits_per_cycle: float
    rate_hz: float
    bitrate: int
    frames: tuple[Frame, ...]

    @property
    def fraction(self) -> float:
        """Share of the bus the cycle occupies (1.0 = saturated)."""
        return self.bits_per_cycle * self.rate_hz / self.bitrate

    @property
    def max_rate_hz(self) -> float:
        """The control rate at which this cycle would fill the bus."""
        return self.bitrate / self.bits_per_cycle

    def describe(self) -> str:
        parts = ", ".join(
            f"{f.name}({f.data_bytes})" + (f"×{f.per_cycle:.3g}" if f.per_cycle != 1 else "")
            for f in self.frames
        )
        return (
            f"bus load {100 * self.fraction:.1f} % at {self.rate_hz:g} Hz on "
            f"{self.bitrate / 1000:g} kbit/s: {self.bits_per_cycle:.0f} bits per cycle "
            f"(worst-case stuffing) = {parts}"
        )


def bus_load(frames: Iterable[Frame], rate_hz: float, bitrate: int) -> BusLoad:
    fs = tuple(frames)
    bits = sum(frame_bits(f.data_bytes) * f.per_cycle for f in fs)
    return BusLoad(bits, rate_hz, bitrate, fs)
