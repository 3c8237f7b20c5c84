"""The hardware boundary: one small driver interface, backends behind a registry.

Control code imports :mod:`stagectl.hardware.interface` and asks the registry
for a backend by name; it never imports a backend module itself.
"""
