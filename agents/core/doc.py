"""Text of the command line's help, from docstrings (used by the CLI and by modules below it)."""

from __future__ import annotations

import re


def describe(doc: str | None) -> str:
    """A verb's ``--help`` description from its module docstring: the first paragraph, whole, without
    its leading ````usage````: and RST quotes ("``twotank report DIR...``: run directories → ..." →
    "Run directories → ...")."""
    para = " ".join((doc or "").strip().split("\n\n")[0].split())
    para = re.sub(r"^``[^`]*``:\s*", "", para)
    para = re.sub(r":\w+:`([^`]*)`", r"\1", para).replace("``", "")
    return para[:1].upper() + para[1:] if para else ""
