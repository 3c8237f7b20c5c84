"""Backends by name, imported only when chosen (as python-can's BACKENDS).

What a backend is (its section, where its driver and preflight live, whether
its stage is software, its injections) is config/backends.py's; this imports
the one chosen, so a missing vendor library fails only for the backend that
needs it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from stagectl.config.backends import BACKENDS
from stagectl.hardware.interface import Driver, DriverError

if TYPE_CHECKING:
    from stagectl.config.schema import RunConfig
    from stagectl.hardware.can.driver import Companion


def _load(where: str) -> Callable[..., Any]:
    module_name, _, name = where.partition(":")
    found: Callable[..., Any] = getattr(importlib.import_module(module_name), name)
    return found


def preflight(cfg: RunConfig) -> None:
    """The backend's own checks of the config that need no device: raise DriverError.

    For CAN: each EDS parses and holds what the backend needs, the DBC loads,
    the bus load fits. Run before anything starts, so bad input is one line.
    """
    where = BACKENDS[cfg.driver.backend].preflight
    if where is not None:
        _load(where)(cfg)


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
        backend = BACKENDS[name]
    except KeyError:
        raise DriverError(f"unknown driver backend {name!r}; known: {sorted(BACKENDS)}") from None
    driver: Driver = _load(backend.driver)(cfg)
    return driver
