"""twotank-lab agents: one sub-package per agent, the shared runtime and the ``twotank`` CLI."""
