"""``twotank agent KIND --config DEPLOY.toml --name NAME [...]``: run one agent of a deploy file.

KIND is a key of :data:`agents.cli.AGENT_KINDS`; the rest of the command line goes to that agent's
``main(argv)`` (options: :func:`agents.runtime.agent.agent_parser`).
"""

from __future__ import annotations

import sys

from agents.cli import AGENT_KINDS, resolve


def cli(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: twotank agent KIND --config DEPLOY.toml [--name NAME] [--rig RIG] [--connect ENDPOINT]...\n"
              f"kinds: {', '.join(AGENT_KINDS)}   (twotank agent KIND --help for the options)")
        return 0 if argv else 2
    kind, rest = argv[0], argv[1:]
    if kind not in AGENT_KINDS:
        print(f"twotank agent: unknown kind {kind!r}; known: {', '.join(AGENT_KINDS)}", file=sys.stderr)
        return 2
    try:
        main = resolve(AGENT_KINDS[kind])
    except ModuleNotFoundError as e:
        print(f"twotank agent {kind}: not available in this build ({e})", file=sys.stderr)
        return 2
    return int(main(rest) or 0)
