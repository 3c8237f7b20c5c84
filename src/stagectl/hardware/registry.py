"""Backends by name, imported only when chosen (as python-can's BACKENDS).

A missing vendor library then fails only for the backend that needs it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from stagectl.hardware.interface import Driver, DriverError

if TYPE_CHECKING:
    from stagectl.config.schema import RunConfig
    from stagectl.hardware.can.driver import Companion

BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("stagectl.hardware.sim", "SimDriver"),
    "can": ("stagectl.hardware.registry", "create_can_driver"),
}


def preflight(cfg: RunConfig) -> None:
    """The backend's own checks of the config that need no device: raise DriverError.

    For CAN: each EDS parses and holds what the backend needs, the DBC loads,
    the bus load fits. Run before anything starts, so bad input is one line.
    """
    if cfg.driver.backend == "can":
        from stagectl.hardware.can.driver import preflight as can_preflight

        can_preflight(cfg)


def can_companion(cfg: RunConfig) -> Companion | None:
    """The emulated rig in a process of its own, if the config asks for one."""
    assert cfg.can is not None
    if not cfg.can.emulator.enabled:
        return None
    from stagectl.hardware.can_emulator.process import EmulatorProcess

    return EmulatorProcess(cfg)


def create_can_driver(cfg: RunConfig) -> Driver:
    """The CAN backend, with its companion (can_companion) started with the driver."""
    from stagectl.hardware.can.driver import CanDriver

    return CanDriver(cfg, can_companion(cfg))


def create_driver(cfg: RunConfig) -> Driver:
    name = cfg.driver.backend
    try:
        module_name, class_name = BACKENDS[name]
    except KeyError:
        raise DriverError(f"unknown driver backend {name!r}; known: {sorted(BACKENDS)}") from None
    module = importlib.import_module(module_name)
    cls = getattr(module, class_name)
    driver: Driver = cls(cfg)
    return driver
