"""Test session set-up: the benchmark and study modules under ``scripts/`` and the worked example
of a plant added outside the package (``docs/examples``) are importable by name — they live
outside the package on purpose: applications and examples, not library code."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for folder in (ROOT / "scripts", ROOT / "docs" / "examples"):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
