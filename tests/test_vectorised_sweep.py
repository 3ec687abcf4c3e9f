"""The vectorised sweep: a grid of controller hyperparameters laid over the batch dimension.

Each grid point must give exactly the metrics of a separate run with that configuration and the
same seed (every grid environment uses environment id 0, hence the same noise stream).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import rknn_torch.app.schema  # noqa: F401  (registers the schema)
from rknn_torch.app.runner import ConfigError, grid_points, run

CONF = str(Path(__file__).resolve().parents[1] / "conf")
BASE = ["steps=12", "logger=none", "case=noise", "seed=4"]


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=overrides)


def test_grid_points_are_the_cartesian_product_in_key_order():
    pts = grid_points({"lam": [1.0, 2.0], "T_c": [0.5, 1.0, 2.0]})
    assert len(pts) == 6
    assert pts[0] == {"lam": 1.0, "T_c": 0.5} and pts[-1] == {"lam": 2.0, "T_c": 2.0}
    assert pts[1] == {"lam": 1.0, "T_c": 1.0}, "the last key varies fastest"


@pytest.mark.parametrize("plant", ["three_tank", "van_de_vusse"])
def test_each_grid_point_equals_a_separate_run_with_that_configuration(plant, tmp_path):
    grid = [
        "grid.sigma0=[2.0,4.0]",
        "grid.lam=[0.01,0.001]",
        "grid.mu0=[0.01,1.0]",
        "grid.bound_penalty=[100.0]",
    ]
    m = run(compose_cfg([*BASE, f"plant={plant}", *grid]), tmp_path / "grid", quiet=True)
    rows = m["grid"]
    assert len(rows) == 8, f"expected 2·2·2·1 = 8 grid points, got {len(rows)}"
    assert m["batch"] == 8
    for i in (0, 3, 5, 7):  # a spread of points (each separate run costs a loop start)
        row = rows[i]
        lam = row["grid.lam"]
        single = run(
            compose_cfg(
                [
                    *BASE,
                    f"plant={plant}",
                    f"controller.sigma0={row['grid.sigma0']}",
                    f"controller.lam=[{lam},{lam}]",
                    f"controller.lm.mu0={row['grid.mu0']}",
                    f"controller.bound_penalty={row['grid.bound_penalty']}",
                ]
            ),
            tmp_path / f"single{i}",
            quiet=True,
        )
        for y, mv in single["outputs"].items():
            for key in ("ise", "iae", "rmse_late"):
                assert row[f"outputs/{y}/{key}/mean"] == pytest.approx(
                    mv[key]["mean"], rel=1e-9, abs=1e-15
                ), f"grid point {i} ({row}): {y} {key} differs from the separate run"
        for u, mv in single["inputs"].items():
            assert row[f"inputs/{u}/du_share_late/mean"] == pytest.approx(
                mv["du_share_late"]["mean"], rel=1e-9, abs=1e-15
            )
    # the grid table is written beside metrics.json
    assert (tmp_path / "grid" / "grid.csv").is_file() and (tmp_path / "grid" / "grid.md").is_file()
    saved = json.loads((tmp_path / "grid" / "metrics.json").read_text())
    assert len(saved["grid"]) == 8


def test_a_t_c_grid_matches_separate_runs(tmp_path):
    m = run(compose_cfg([*BASE, "grid.T_c=[0.5,2.0]"]), tmp_path / "grid", quiet=True)
    for row in m["grid"]:
        single = run(
            compose_cfg([*BASE, f"controller.T_c={row['grid.T_c']}"]),
            tmp_path / f"s{row['grid.T_c']}",
            quiet=True,
        )
        assert row["outputs/y1/ise/mean"] == pytest.approx(single["outputs"]["y1"]["ise"]["mean"], rel=1e-9)


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["grid.sigma0=[0.0,2.0]"], "grid.sigma0"),
        (["grid.T_c=[-1.0]"], "grid.T_c"),
        (["grid.lam=[-0.1]"], "grid.lam"),
        (["grid.lam=[0.1]", "batch=2"], "batch"),
    ],
)
def test_bad_grids_fail_before_the_run_naming_the_key(overrides, key, tmp_path):
    with pytest.raises(ConfigError, match=f"^{key}: "):
        run(compose_cfg([*BASE, *overrides]), tmp_path, quiet=True)
    assert not (tmp_path / "metrics.json").exists()


def test_an_unknown_grid_key_fails_through_the_schema():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="horizon"):
        compose_cfg([*BASE, "grid.horizon=[3,5]"])
