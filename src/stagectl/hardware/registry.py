"""Backends by name, imported only when chosen (as python-can's BACKENDS).

A missing vendor library then fails only for the backend that needs it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from stagectl.hardware.interface import Driver, DriverError

if TYPE_CHECKING:
    from stagectl.config.schema import RunConfig

BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("stagectl.hardware.sim", "SimDriver"),
}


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
