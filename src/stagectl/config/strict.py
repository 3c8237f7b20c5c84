"""The base of every config model: strict types, unknown keys refused, frozen, finite.

``allow_inf_nan=False`` applies to every float of every section: TOML writes
``inf`` and ``nan`` as plain values, and an infinite limit or gain is a
switched-off check, never a setting.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
#: A position on an axis. ±10 m holds every stage this software drives, and keeps
#: counts (position × resolution) inside a drive's 32-bit registers.
Position = Annotated[float, Field(ge=-1.0e4, le=1.0e4)]
#: A duration a person sets: at most a day.
Seconds = Annotated[float, Field(gt=0, le=86400)]
NonNegativeSeconds = Annotated[float, Field(ge=0, le=86400)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)
