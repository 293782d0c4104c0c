"""``twotank agent KIND --config DEPLOY.toml --name NAME [...]``: run one agent of a deploy file.

KIND is a registered agent kind (:func:`agents.bus.registry.kinds`); the rest of the command
line goes to :func:`agents.bus.agent.run_agent` with that kind's descriptor (options:
:func:`agents.bus.agent.agent_parser` and the kind's own).
"""

from __future__ import annotations

import sys

from agents.core.config import ConfigError
from agents.bus.agent import run_agent
from agents.bus.registry import kinds, lookup


def cli(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: twotank agent KIND --config DEPLOY.toml [--name NAME] [--rig RIG] [--connect ENDPOINT]...\n"
              f"kinds: {', '.join(kinds())}   (twotank agent KIND --help for the options)")
        return 0 if argv else 2
    kind, rest = argv[0], argv[1:]
    try:
        spec = lookup(kind)
    except ConfigError as e:
        print(f"twotank agent: {e}", file=sys.stderr)
        return 2
    return int(run_agent(spec, rest) or 0)
