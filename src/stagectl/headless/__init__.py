"""Headless runs: the controller closed around the simulated stage, as fast as possible."""
