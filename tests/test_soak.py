"""The soak script in small (slow-marked): no non-finite value, bounded Θ, no drift."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("soak", ROOT / "scripts" / "soak.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_a_short_soak_stays_finite_bounded_and_without_drift(tmp_path):
    res = _load().soak(steps=2400, batch=8, chunk=800, out=tmp_path)
    assert res["ok"], f"soak checks failed: {res['chunks']}"
    assert all(c["nonfinite_steps"] == 0 for c in res["chunks"])
    assert (tmp_path / "soak.json").is_file()
