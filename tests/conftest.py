"""Test session set-up: the benchmark and study modules under ``scripts/`` are importable by name
(they live outside the package on purpose: they are applications, not library code)."""

from __future__ import annotations

import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
if str(SCRIPTS) not in sys.path:
    sys.path.insert(0, str(SCRIPTS))
