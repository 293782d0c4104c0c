"""Where the install lives: the root that holds ``agents/``, ``twotank_msgs/`` and ``deploy/``."""

from __future__ import annotations

from pathlib import Path

#: The install root (a git checkout, or not): holds agents/, twotank_msgs/ and deploy/.
ROOT = Path(__file__).resolve().parents[2]
#: The deploy files, scenarios, gains and firmware shipped with the project.
DEPLOY_DIR = ROOT / "deploy"
