"""The add-a-plant path of docs/add_a_plant.md, end to end, on a plant the package does not ship.

``docs/examples/quadruple_tank.py`` (one module: metadata, ``f`` and ``g``, no partials) and
``docs/examples/conf/plant/quadruple_tank.yaml`` (its scenario data) are all there is: the run
script, the comparison script and the contract tests (``tests/test_plants.py`` runs over it) work
for it without any other file edited. The same path inside the package is how the 4-state CSTR
was added.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from rknn_torch.app.compose import compose_config
from rknn_torch.app.runner import run
from rknn_torch.plants import PLANTS

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "examples"
SEARCH = f"hydra.searchpath=[file://{EXAMPLE / 'conf'}]"


def test_the_example_plant_has_no_hand_partials_and_gets_them_from_torch_func():
    import quadruple_tank

    from rknn_torch.plants.base import Plant

    assert PLANTS["quadruple_tank"] is quadruple_tank.QuadrupleTank
    assert quadruple_tank.QuadrupleTank.f_jac is Plant.f_jac, "the example relies on the torch.func default"


@pytest.mark.slow  # ~35 s (CI runs it)
def test_the_run_script_runs_the_example_plant_from_its_own_files(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": f"{EXAMPLE}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    cmd = [sys.executable, "scripts/run.py", "experiment=quadruple_tank_staircase", SEARCH, "steps=40"]
    res = subprocess.run(
        [*cmd, "logger=none", f"hydra.run.dir={out}"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["outputs"]) == {"h1", "h2"} and m["steps"] == 40 and m["nonfinite_steps"]["worst"] == 0


@pytest.mark.slow  # ~45 s (CI runs it)
def test_the_example_plant_tracks_its_staircase_in_every_case(tmp_path):
    # measured (steady-state error, worst stretch): nominal 0.0002 % over 300 steps (two levels),
    # noise 0.02 % and uncertain (γ1 drifting, estimated) 0.005 % over 200; bound 1 %
    for case, steps in (("nominal", 300), ("noise", 200), ("uncertain", 200)):
        ref = "uncertain" if case == "uncertain" else "staircase"
        cfg = compose_config(
            ["plant=quadruple_tank", f"case={case}", f"reference={ref}", "logger=none", f"steps={steps}"],
            extra_dir=EXAMPLE / "conf",
        )
        m = run(cfg, tmp_path / case, quiet=True)
        sse = max(v.get("steady_state_rel_error", {}).get("worst", 0.0) for v in m["outputs"].values())
        assert sse < 0.01, f"{case}: steady-state error {100 * sse:.3f} %"
        assert m["nonfinite_steps"]["worst"] == 0 and m["bound_violations"]["worst"] == 0


@pytest.mark.slow  # ~9 s (CI runs it)
def test_the_comparison_script_runs_the_example_plant_with_every_controller(tmp_path):
    from compare import main

    ctrls = ["rknn", "nmpc_rk", "pid"]
    res = main(
        [
            "--conf-dir",
            str(EXAMPLE / "conf"),
            "--experiments",
            "quadruple_tank_staircase",
            "--steps",
            "20",
            "--controllers",
            *ctrls,
            "--out",
            str(tmp_path),
        ]
    )
    assert set(res["quadruple_tank_staircase"]) == set(ctrls)
    md = (tmp_path / "comparison.md").read_text()
    for c in ctrls:
        assert f"| quadruple_tank_staircase | {c} | h1 |" in md
    # the PID's pairing and gains came from the generic rule, for a plant it has never seen
    from rknn_torch.baselines import PIDController

    pid = PIDController("quadruple_tank")
    assert pid.tuning.pairing == (0, 1) and all(k > 0 for k in pid.tuning.kp)
    assert torch.isfinite(pid.tuning.G).all()
