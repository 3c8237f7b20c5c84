"""The pure control core: impedance filter, reference generators, ILC.

Nothing here does I/O, starts threads or reads a clock. Every step function
takes its parameters and state explicitly and returns the new state, so the
same code runs interpreted in tests, compiled in the headless runner, and one
tick at a time in the daemon.
"""
