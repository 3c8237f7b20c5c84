"""Typed, strict run configuration: TOML in, validated models out.

Every field is bounded and unknown keys are errors. :func:`load_config`
raises :class:`ConfigError` whose message is one line naming the field.
"""

from stagectl.config.load import ConfigError, load_config, parse_config
from stagectl.config.schema import RunConfig

__all__ = ["ConfigError", "RunConfig", "load_config", "parse_config"]
