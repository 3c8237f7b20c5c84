"""CiA 402 homing (mode 6), run by the drives while the control loop keeps ticking.

Homing takes seconds and its steps block (a mode change is an SDO and its read
back), so it runs on a thread of its own: the loop goes on sending SYNC, each
drive's RPDO and the host's heartbeat, reading the statuswords from the TPDOs,
and the supervisor keeps watching the force meanwhile. The thread touches a
drive only through its SDOs and the controlword the loop sends; a stop (the
driver's safe stop) takes the lock, so no homing step can follow it.

Per axis, Z first so that X travels with the tool up:
1. mode 6 by SDO, read back from 0x6061;
2. controlword bit 4 (start), in the cyclic RPDO;
3. wait for statusword bits 12 (homing attained) and 10 (target reached), or
   bit 13 (homing error), or the axis's homing.timeout_s;
4. bit 4 off; the target set to where the drive stopped; mode 8 (CSP) back.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

from stagectl.hardware.can import protocol as p
from stagectl.hardware.can.cia402 import Cia402Axis
from stagectl.hardware.interface import DriverError

POLL_S = 0.005


def write_homing(axis: Cia402Axis) -> None:
    """The axis's homing parameters by SDO, read back (at bring-up, for mode cia402)."""
    h = axis.section.homing
    od = axis.node.object_dictionary
    for index in (p.HOME_OFFSET, p.HOMING_METHOD, p.HOMING_SPEEDS, p.HOMING_ACCELERATION):
        if index not in od:
            raise DriverError(
                f"drive {axis.name} (node {axis.node.id}): its EDS has no 0x{index:04X},"
                f' so it cannot home; set can.{axis.name}.homing.mode = "absolute" if its'
                " position is absolute"
            )
    per_mm = abs(axis.scale.counts_per_mm)
    axis.write(p.HOMING_METHOD, None, h.method)
    axis.write(p.HOMING_SPEEDS, 1, round(h.search_speed_mm_per_s * per_mm))
    axis.write(p.HOMING_SPEEDS, 2, round(h.zero_speed_mm_per_s * per_mm))
    axis.write(p.HOMING_ACCELERATION, None, round(h.acceleration_mm_per_s2 * per_mm))
    axis.write(p.HOME_OFFSET, None, axis.scale.to_counts(h.position_mm))


class HomingJob:
    """One homing of ``axes`` in order; ``problem`` names why it failed, if it did."""

    def __init__(self, axes: Sequence[Cia402Axis]) -> None:
        self.axes = list(axes)
        self.lock = threading.Lock()  # a stop and a homing step never interleave
        self.stopped = False
        self.problem: str | None = None
        self.current: Cia402Axis | None = None  # the axis homing now
        self.thread = threading.Thread(target=self._run, name="homing", daemon=True)

    @property
    def running(self) -> bool:
        return self.thread.is_alive()

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        """No homing step after this returns (the caller then stops the drives)."""
        with self.lock:
            self.stopped = True

    def join(self, timeout_s: float) -> None:
        """Wait for the thread (an SDO in flight ends within its timeout); an error if not."""
        if self.thread.ident is not None:
            self.thread.join(timeout_s)
            if self.thread.is_alive():
                raise DriverError(f"homing did not stop within {timeout_s:g} s")

    def _step(self, action: str, axis: Cia402Axis, controlword: int | None = None) -> None:
        with self.lock:
            if self.stopped:
                raise _StoppedError
            if controlword is not None:
                axis.controlword = controlword
            elif action == "target":
                axis.target_counts = axis.position_counts

    def _run(self) -> None:
        axis = self.axes[0] if self.axes else None
        try:
            for axis in self.axes:
                self._home(axis)
        except _StoppedError:
            self.problem = "homing was stopped before it finished"
        except DriverError as exc:
            self.problem = str(exc)
        except Exception as exc:  # noqa: BLE001 - a thread's error is reported, not lost
            self.problem = f"homing {getattr(axis, 'name', '?')}: {type(exc).__name__}: {exc}"

    def _mode(self, axis: Cia402Axis, mode: int) -> None:
        self._step("check", axis)
        axis.write(p.MODES_OF_OPERATION, None, mode, check=False)
        deadline = time.monotonic() + axis.bringup_timeout_s
        while axis.read(p.MODES_DISPLAY) != mode:
            self._step("check", axis)
            if time.monotonic() > deadline:
                raise DriverError(f"drive {axis.name}: 0x6061 did not report mode {mode}")
            time.sleep(POLL_S)

    def _home(self, axis: Cia402Axis) -> None:
        h = axis.section.homing
        axis.homed = False
        self.current = axis
        self._step("target", axis)
        self._mode(axis, p.MODE_HOMING)
        seen = axis.tpdos  # statuswords from before the start do not count
        self._step("start", axis, p.CW_ENABLE | p.CW_HOMING_START)
        deadline = time.monotonic() + h.timeout_s
        done = p.SW_HOMING_ATTAINED | p.SW_TARGET_REACHED
        while True:
            self._step("check", axis)
            sw = axis.statusword
            if axis.tpdos > seen + 1 and sw & p.SW_HOMING_ERROR:
                raise DriverError(f"drive {axis.name}: homing error (statusword 0x{sw:04X})")
            if axis.tpdos > seen + 1 and sw & done == done:
                break
            if p.state_name(sw) != "OPERATION ENABLED" and axis.tpdos > seen + 1:
                raise DriverError(f"drive {axis.name}: left OPERATION ENABLED while homing")
            if time.monotonic() > deadline:
                raise DriverError(
                    f"drive {axis.name}: homing (method {h.method}) did not finish within"
                    f" can.{axis.name}.homing.timeout_s = {h.timeout_s:g} s"
                )
            time.sleep(POLL_S)
        self._step("stop", axis, p.CW_ENABLE)
        self._step("target", axis)  # where the drive stopped, in its new frame
        self._mode(axis, p.MODE_CSP)
        self._step("target", axis)
        axis.homed = True
        self.current = None


class _StoppedError(Exception):
    """The driver stopped the homing (a safe stop)."""
