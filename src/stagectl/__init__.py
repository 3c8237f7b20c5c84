"""stagectl: a controller for force-controlled contact work.

Position-based impedance control with an adaptive reference generator and
iterative learning (Liang, Zhao, Li, Ding), a simulated stage, and tools to
record, replay and report runs.
"""

__version__ = "0.1.0"
