"""The control process's entry point, as `stagectl serve` spawns it.

The spawning process pickles a reference to :func:`main` and needs nothing of what
it runs: the loop imports numba and loads its compiled tick, 0.25 s that the main
process would spend before the spawn; this way only the control process imports
it, while the main process imports its web layer on the other core.
"""

from __future__ import annotations

from typing import Any


def main(*args: Any) -> None:
    """The control loop (daemon/loop.py: control_main) with the daemon's arguments."""
    from stagectl.daemon.loop import control_main

    control_main(*args)
