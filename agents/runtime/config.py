"""Moved to :mod:`agents.core.config` (the loader is core: the closed loop uses it too). This alias
keeps old imports working for now; new code imports ``agents.core.config``."""

from agents.core.config import *  # noqa: F401,F403
from agents.core.config import ConfigError, apply_overrides, decode, include_file, load, parse_value, read_toml  # noqa: F401
