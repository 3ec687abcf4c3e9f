"""Bad checkpoints and output paths: one :class:`ConfigError` naming the problem, before any work,
and nothing already written lost — a corrupt, empty or foreign ``controller.init`` / ``resume=``
file, a run's resume checkpoint given as ``controller.init``, a run or pretraining whose output
directory holds its own source checkpoint, a warm start of the wrong batch, pretraining settings
that empty the fit, and a ``scale_checkpoint`` output that is no file to write."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import scale_checkpoint as sc
import torch
from helpers import cli

from rknn_torch.app.compose import compose_config
from rknn_torch.app.pretrain import pretrain, validate_pretrain
from rknn_torch.app.runner import check_before_run, load_checkpoint, run
from rknn_torch.checkpoint import check_not_source, read_controller, save_controller, scale_checkpoint
from rknn_torch.config import ConfigError
from rknn_torch.control.rbf import RBFLayout
from rknn_torch.plants import make_plant

ROOT = Path(__file__).resolve().parents[1]


def three_tank_checkpoint(path: Path, batch: int = 1) -> Path:
    """A three-tank checkpoint of the default network with nonzero weights (``batch`` rows): it
    fits a run's network (the run adopts its neurons and features), no fit needed."""
    plant = make_plant("three_tank")
    feats = plant.controller_features()
    S = int(compose_config(["logger=none"])["controller"]["neurons"])
    Z = RBFLayout(S, plant.n_u, plant.n_u + len(feats)).Z
    theta = torch.full((batch, Z), 0.1, dtype=torch.float64)
    return save_controller(path, theta, "three_tank", tuple(feats), plant.n_u, S, 1.0)


@pytest.fixture
def good(tmp_path: Path) -> Path:
    return three_tank_checkpoint(tmp_path / "good.pt")


# ---- 1. a file torch cannot read, or a directory ------------------------------------------------
def bad_files(tmp_path: Path, good: Path) -> dict[str, tuple[Path, str]]:
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(good.read_bytes()[:300])
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    js = tmp_path / "cfg.json"
    js.write_text(json.dumps({"format_version": 1}))
    folder = tmp_path / "folder.pt"
    folder.mkdir()
    return {
        "truncated": (trunc, "is not a readable checkpoint (PytorchStreamReader"),
        "empty": (empty, "is not a readable checkpoint (the file is empty)"),
        "json": (js, "is not a readable checkpoint ("),
        "directory": (folder, "is a directory, not a checkpoint file"),
    }


@pytest.mark.parametrize("kind", ["truncated", "empty", "json", "directory"])
def test_an_unreadable_checkpoint_is_a_config_error_naming_it(kind, tmp_path, good):
    path, says = bad_files(tmp_path, good)[kind]
    with pytest.raises(ConfigError) as err:
        read_controller(path)
    assert str(err.value).startswith(f"controller.init: {path} ") and says in str(err.value)
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="scale_checkpoint: .* (readable|directory)"):
        scale_checkpoint(path, tmp_path / "out.pt", {"u1": 0.5})
    assert not (tmp_path / "out.pt").exists()


def test_a_missing_checkpoint_is_still_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="controller.init: no checkpoint at"):
        read_controller(tmp_path / "nothing.pt")


def test_a_directory_holding_a_controller_checkpoint_is_named(tmp_path):
    three_tank_checkpoint(tmp_path / "run" / "controller.pt")
    with pytest.raises(
        ConfigError, match=r"is a directory, not a checkpoint file \(did you mean .*controller.pt"
    ):
        read_controller(tmp_path / "run")


def test_a_truncated_resume_checkpoint_is_a_config_error(tmp_path, good):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "checkpoint.pt").write_bytes(good.read_bytes()[:300])
    with pytest.raises(ConfigError, match=r"^resume: .*checkpoint.pt is not a readable checkpoint \("):
        load_checkpoint(run_dir)
    with pytest.raises(ConfigError, match="resume: takes a run's directory, and .* is a file"):
        load_checkpoint(good)


def test_a_runs_resume_checkpoint_as_controller_init_says_what_it_is(tmp_path):
    path = tmp_path / "run" / "checkpoint.pt"
    path.parent.mkdir()
    torch.save({"format_version": 3, "config": {}, "state": {}, "traj": {}, "wall_s": 0.0}, path)
    with pytest.raises(ConfigError) as err:
        read_controller(path)
    msg = str(err.value)
    assert "a run's resume checkpoint" in msg and f"resume={path.parent}" in msg
    assert str(path.parent / "controller.pt") in msg and "format" not in msg


def test_the_command_line_shows_a_truncated_warm_start_as_one_error_line(tmp_path, good):
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(good.read_bytes()[:300])
    out = tmp_path / "r"
    res = cli(f"controller.init={trunc}", "steps=3", "logger=none", f"hydra.run.dir={out}")
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith(f"error: controller.init: {trunc} is not a readable checkpoint")
    assert "Traceback" not in res.stderr and not out.exists()


# ---- 2. an output directory that holds the source checkpoint ------------------------------------
def test_a_run_refuses_to_write_over_its_own_warm_start(tmp_path, good):
    out = tmp_path / "r1c"
    src = three_tank_checkpoint(out / "controller.pt", batch=2)
    before = src.read_bytes()
    cfg = compose_config(["logger=none", "steps=3", "batch=2", f"controller.init={src}"])
    with pytest.raises(ConfigError, match=r"controller.init: .*r1c/controller.pt is the file the run writes"):
        run(cfg, out, quiet=True)
    assert src.read_bytes() == before and sorted(os.listdir(out)) == ["controller.pt"]


def test_a_pretraining_refuses_to_write_over_its_own_warm_start(tmp_path):
    out = tmp_path / "p"
    src = three_tank_checkpoint(out / "controller.pt")
    before = src.read_bytes()
    tiny = ["pretrain.batch=2", "pretrain.steps=5", "pretrain.hold_min=2", "pretrain.hold_max=3"]
    tiny += ["pretrain.fit_iterations=1", "pretrain.validate_batch=0"]  # cheap, should it ever run
    cfg = compose_config(["logger=none", *tiny, f"controller.init={src}"], config_name="pretrain")
    with pytest.raises(ConfigError, match="is the file the pretraining writes"):
        pretrain(cfg, out, quiet=True)
    assert src.read_bytes() == before and sorted(os.listdir(out)) == ["controller.pt"]


@pytest.mark.parametrize("script", ["run.py", "pretrain.py"])
def test_the_command_line_refuses_its_own_source_before_hydra_writes(tmp_path, script):
    """The preflight sees ``hydra.run.dir``: Hydra writes no .hydra/ nor error.txt beside the
    checkpoint it refuses to replace (relative paths as well: the check resolves them)."""
    out = tmp_path / "own"
    src = three_tank_checkpoint(out / "controller.pt")
    before = src.read_bytes()
    rel = os.path.relpath(out, ROOT)
    res = subprocess.run(
        [
            sys.executable,
            f"scripts/{script}",
            f"controller.init={src}",
            "logger=none",
            f"hydra.run.dir={rel}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2, res.stderr
    what = "the run" if script == "run.py" else "the pretraining"
    assert res.stderr.startswith(f"error: controller.init: {src} is the file {what} writes"), res.stderr
    assert "Traceback" not in res.stderr
    assert sorted(os.listdir(out)) == ["controller.pt"] and src.read_bytes() == before


def test_the_source_check_sees_through_a_link(tmp_path, good):
    link = tmp_path / "out" / "controller.pt"
    link.parent.mkdir()
    link.symlink_to(good)
    with pytest.raises(ConfigError, match="controller.init: .*good.pt is the file the run writes"):
        check_not_source(link, {"controller.init": str(good)}, "the run")
    check_not_source(tmp_path / "other" / "controller.pt", {"controller.init": str(good)}, "the run")


# ---- 3. the warm start's batch, in the preflight ------------------------------------------------
def test_the_preflight_checks_the_warm_starts_batch(tmp_path):
    src = three_tank_checkpoint(tmp_path / "two.pt", batch=2)
    says = "controller.init: checkpoint holds 2 environments' weights, run has 3"
    with pytest.raises(ConfigError, match=says):
        check_before_run(compose_config(["logger=none", "batch=3", f"controller.init={src}"]))
    check_before_run(compose_config(["logger=none", "batch=2", f"controller.init={src}"]))
    cfg = compose_config(
        ["logger=none", "pretrain.batch=3", f"controller.init={src}"], config_name="pretrain"
    )
    with pytest.raises(ConfigError, match=says):
        validate_pretrain(cfg)


# ---- 4. pretraining settings that empty the fit -------------------------------------------------
PRETRAIN_BAD = [
    (["pretrain.newton_iterations=0"], "pretrain.newton_iterations: must be ≥ 1", "got 0"),
    (["pretrain.newton_iterations=-3"], "pretrain.newton_iterations: must be ≥ 1", "got -3"),
    (
        ["pretrain.r_min=[0.3,0.1]", "pretrain.r_max=[0.2,0.2]"],
        "pretrain.r_min: must keep r_min ≤ r_max for every output",
        "got r_min 0.3 > r_max 0.2 at output 0",
    ),
    (["pretrain.r_min=[5.0,0.1]"], "pretrain.r_min: must keep r_min ≤ r_max", "pretrain.r_max null"),
    (["pretrain.r_max=[0.01,0.2]"], "pretrain.r_max: must keep r_min ≤ r_max", "pretrain.r_min null"),
    (["pretrain.r_min=[0.1]"], "pretrain.r_min: must be null or 2 values", "got [0.1]"),
    (["pretrain.r_min=[nan,0.1]"], "pretrain.r_min: must be null or finite numbers", "got [nan, 0.1]"),
    (
        ["pretrain.select_scales=[]", "pretrain.fit_start=best"],
        "pretrain.select_scales: must be non-empty with validate_batch > 0 and fit_start=best",
        "got []",
    ),
    (["pretrain.select_scales=[0.5,-1]"], "pretrain.select_scales: must be finite", "got [0.5, -1.0]"),
    (["pretrain.select_scales=[nan]"], "pretrain.select_scales: must be finite", "got [nan]"),
]


@pytest.mark.parametrize(("args", "says", "got"), PRETRAIN_BAD, ids=[" ".join(a) for a, _, _ in PRETRAIN_BAD])
def test_a_pretraining_setting_that_empties_the_fit_is_refused(args, says, got):
    with pytest.raises(ConfigError) as err:
        validate_pretrain(compose_config(["logger=none", *args], config_name="pretrain"))
    assert str(err.value).startswith(says) and got in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "args",
    [
        ["pretrain.select_scales=[]", "pretrain.validate_batch=0"],  # no selection: the scales unused
        ["pretrain.select_scales=[]"],  # fit_start=pi: the unfitted PI law is still a candidate
        ["pretrain.r_min=[0.1,0.1]", "pretrain.r_max=[0.3,0.3]", "pretrain.newton_iterations=1"],
    ],
)
def test_valid_pretraining_settings_still_pass(args):
    validate_pretrain(compose_config(["logger=none", *args], config_name="pretrain"))


# ---- 5. a scale_checkpoint output that is no file to write --------------------------------------
@pytest.mark.parametrize("overwrite", [False, True])
def test_scale_checkpoint_refuses_an_output_that_is_no_file(tmp_path, good, overwrite):
    folder = tmp_path / "folder"
    folder.mkdir()
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    flag = ["--overwrite"] if overwrite else []
    for out, says in (
        (str(folder), "is a directory; name a file"),
        ("", "the output path is empty"),
        (str(blocker / "x.pt"), "is a file, not a directory"),
    ):
        with pytest.raises(ConfigError, match=f"scale_checkpoint: .*{says}"):
            sc.main([str(good), "--hold-inputs", "u1", "--out", out, *flag])
    assert sorted(os.listdir(tmp_path)) == ["a_file", "folder", "good.pt"] and not os.listdir(folder)


def test_save_controller_refuses_a_directory_and_leaves_no_tmp_file(tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    with pytest.raises(ConfigError, match="is a directory"):
        save_controller(folder, torch.zeros(1, 3), "three_tank", ("e1",), 2, 1, 1.0)
    assert sorted(os.listdir(tmp_path)) == ["folder"]
