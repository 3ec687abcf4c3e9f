"""``scripts/warmstart_compare.py`` and ``scripts/cold_spread.py`` as a user meets them: bad input is
one ``error:`` line with exit status 2 and no traceback, before any work (a pretraining, a run),
and the Markdown of ``--out`` never overwrites a file the comparison reads.

The scripts' ``main`` runs in-process under :func:`rknn_torch.app.cli.run_script`, as their
``__main__`` does; the work they would do is replaced by a failure, so a check that came after it
fails the test instead of running it."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import cold_spread as cs
import pytest
import warmstart_compare as wc
from hydra.errors import MissingConfigException

from rknn_torch.app.cli import check_out, positive_int, run_script
from rknn_torch.config import ConfigError
from rknn_torch.control import RKNNController
from rknn_torch.plants.registry import PLANTS

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"warmstart_compare": wc.main, "cold_spread": cs.main}
FAST = {  # tiny sizes: a check that is missed would run this little, were it not for `no_work`
    "warmstart_compare": ["--steps", "5", "--no-limit", "--experiments", "tts_nominal_staircase"],
    "cold_spread": ["--steps", "5", "--no-heldout", "--experiments", "tts_nominal_staircase"],
}


@pytest.fixture
def no_work(monkeypatch):
    """No pretraining, comparison or spread may start; no traceback-on-demand from the session."""

    def fail(*_a, **_k):
        pytest.fail("the work started before the bad input was refused")

    monkeypatch.setattr(wc.pt, "pretrain", fail)
    monkeypatch.setattr(wc, "side_by_side", fail)
    monkeypatch.setattr(wc, "heldout", fail)
    monkeypatch.setattr(cs, "spread", fail)
    monkeypatch.setattr(cs, "heldout_spread", fail)
    monkeypatch.setattr(sys, "argv", ["script"])
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)


def refused(script: str, argv: list[str], capsys) -> str:
    """Run ``script``'s main as its ``__main__`` does; it must exit with status 2 and no
    traceback. Returns the last line of stderr (the error)."""
    with pytest.raises(SystemExit) as exc:
        run_script(lambda: SCRIPTS[script](argv))
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert "Traceback" not in err, err
    return err.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """Weights of the default network of the three tanks and of the CSTR."""
    folder = tmp_path_factory.mktemp("ckpt")
    return {p: RKNNController(p, seed=5).save_weights(folder / f"{p}.pt") for p in ("three_tank", "cstr")}


def warm(checkpoints, *extra: str) -> list[str]:
    return ["--plants", "three_tank", "--checkpoint", f"three_tank={checkpoints['three_tank']}", *extra]


# 1. Hydra's composition errors: one line, as run.py gives them


def test_run_script_prints_a_hydra_error_as_one_line_with_status_2(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["script"])
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)

    def missing():
        raise MissingConfigException("In 'config': Could not find 'experiment/x'", "experiment/x")

    with pytest.raises(SystemExit) as exc:
        run_script(missing)
    assert exc.value.code == 2
    assert capsys.readouterr().err == "error: In 'config': Could not find 'experiment/x'\n"


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_an_unknown_key_in_the_overrides_is_named(script, checkpoints, no_work, capsys):
    start = warm(checkpoints) if script == "warmstart_compare" else ["--plants", "three_tank"]
    argv = ["controller.horizn=3", *start, *FAST[script]]  # overrides first: --plants takes what follows
    assert refused(script, argv, capsys).startswith("error: controller.horizn: unknown key")


def test_an_unknown_experiment_is_named(no_work, capsys):
    argv = ["--plants", "three_tank", "--experiments", "tts_nominal_staircas", "--steps", "5", "--no-heldout"]
    err = refused("cold_spread", argv, capsys)
    assert "--experiments tts_nominal_staircas:" in err and "Could not find" in err, err


# 2. a count that is not ≥ 1


@pytest.mark.parametrize("script", sorted(SCRIPTS))
@pytest.mark.parametrize(("option", "value"), [("--threads", "0"), ("--threads", "-1"), ("--batch", "0")])
def test_a_count_below_1_is_an_argument_error(script, option, value, no_work, capsys):
    err = refused(script, ["--plants", "three_tank", *FAST[script], option, value], capsys)
    assert err.endswith(f"error: argument {option}: must be ≥ 1, got {value}"), err


def test_positive_int():
    assert positive_int("3") == 3
    for bad, says in (("0", "must be ≥ 1, got 0"), ("x", "expected an integer ≥ 1, got 'x'")):
        with pytest.raises(argparse.ArgumentTypeError, match=says):
            positive_int(bad)


# 3. an unknown plant, before the work of the plants before it


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_an_unknown_plant_is_refused_naming_the_registered_ones(script, tmp_path, no_work, capsys):
    out = tmp_path / "x.md"
    err = refused(script, ["--plants", "three_tank", "foo", *FAST[script], "--out", str(out)], capsys)
    # every registered plant (another test module may have registered its own)
    assert {"cstr", "three_tank", "van_de_vusse"} <= set(PLANTS)
    assert err.endswith(f"error: --plants ['foo']: no such plant; registered: {sorted(PLANTS)}"), err
    assert not out.exists()


# 4. an --out that cannot be written, or is the checkpoint read


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_an_out_that_cannot_be_written_is_refused_before_any_work(
    script, tmp_path, checkpoints, no_work, capsys
):
    blocker = tmp_path / "a_file"
    blocker.write_text("kept")
    start = warm(checkpoints) if script == "warmstart_compare" else ["--plants", "three_tank"]
    for out, says in (
        (blocker / "x.md", f"--out: the output {blocker / 'x.md'} cannot be written ({blocker} is a file"),
        (tmp_path, f"--out: the output {tmp_path} is a directory; name a file"),
    ):
        err = refused(script, [*start, *FAST[script], "--out", str(out)], capsys)
        assert f"error: {says}" in err, err
    assert blocker.read_text() == "kept"


def test_an_out_that_is_a_compared_checkpoint_is_refused(tmp_path, checkpoints, no_work, capsys):
    ckpt = tmp_path / "w.pt"
    ckpt.write_bytes(checkpoints["three_tank"].read_bytes())
    before = ckpt.read_bytes()
    os.symlink(ckpt, tmp_path / "link.md")
    os.link(ckpt, tmp_path / "hard.md")
    for out in (ckpt, tmp_path / "link.md", tmp_path / "hard.md"):
        argv = ["--plants", "three_tank", "--checkpoint", f"three_tank={ckpt}", *FAST["warmstart_compare"]]
        err = refused("warmstart_compare", [*argv, "--out", str(out)], capsys)
        assert "which the Markdown would overwrite" in err and str(ckpt) in err, err
    assert ckpt.read_bytes() == before


def test_an_existing_markdown_file_is_rewritten_not_refused(tmp_path):
    out = tmp_path / "old.md"
    out.write_text("a previous result")
    check_out(out, [tmp_path / "other.pt"])
    check_out(tmp_path / "new" / "deeper" / "x.md")  # parents are made
    check_out(None)
    with pytest.raises(ConfigError, match="is the input"):
        check_out(out, [out])


# 5. warmstart_compare: every check before the pretraining it runs


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--steps", "0"], "error: argument --steps: must be ≥ 1, got 0"),
        (["--experiments", "tts_nominal_staircas"], "Could not find 'experiment/tts_nominal_staircas'"),
        (["controller.horizn=3"], "error: controller.horizn: unknown key"),
        (["controller.horizon=-3"], "error: controller.horizon: must be ≥ 2"),
        (["--pretrain", "pretrain.foo=1"], "error: pretrain.foo: unknown key (no such setting"),
        (["--pretrain", "pretrain.batch=0"], "error: pretrain.batch: must be ≥ 1, got 0"),
    ],
)
def test_warmstart_compare_checks_everything_before_pretraining(argv, says, no_work, capsys):
    """No checkpoint: each plant would be pretrained first (≤ 100 s each), then compared."""
    overrides = [a for a in argv if "=" in a and not a.startswith("pretrain.")]
    options = [a for a in argv if a not in overrides]
    err = refused("warmstart_compare", [*overrides, "--plants", "three_tank", "cstr", *options], capsys)
    assert says in err, err


# 6. warmstart_compare: contradictory --checkpoint, --plants and --experiments


@pytest.mark.parametrize(
    ("given", "says"),
    [
        (
            "three_tank={cstr}",
            "error: --checkpoint three_tank={cstr}: a checkpoint of plant 'cstr', not of 'three_tank'",
        ),
        ("three_tanks={three_tank}", "plant 'three_tanks' is not of --plants ['three_tank']"),
        ("three_tank:{three_tank}", "error: --checkpoint three_tank:{three_tank}: expected PLANT=PATH"),
    ],
)
def test_a_checkpoint_that_does_not_fit_the_plants_is_refused(given, says, checkpoints, no_work, capsys):
    given, says = given.format(**checkpoints), says.format(**checkpoints)
    argv = ["--plants", "three_tank", "--checkpoint", given, *FAST["warmstart_compare"]]
    assert says in refused("warmstart_compare", argv, capsys)


def test_a_plant_given_two_checkpoints_is_refused(checkpoints, no_work, capsys):
    """Which of the two was meant? (Before, the last one was compared without a word.)"""
    first, second = checkpoints["three_tank"], checkpoints["three_tank"].with_name("other.pt")
    argv = [*warm(checkpoints), "--checkpoint", f"three_tank={second}", *FAST["warmstart_compare"]]
    err = refused("warmstart_compare", argv, capsys)
    assert err.endswith(
        f"error: --checkpoint three_tank={second}: plant 'three_tank' already has one ({first}); "
        "give one per plant"
    ), err


def test_pretrain_overrides_with_nothing_to_pretrain_are_named_as_unused(checkpoints, no_work, capsys):
    """Every plant has a checkpoint: the --pretrain overrides are said to be unused (before, they
    were ignored without a word) before the comparison starts, which ``no_work`` stops here."""
    argv = [*warm(checkpoints), "--pretrain", "pretrain.steps=50", *FAST["warmstart_compare"]]
    with pytest.raises(pytest.fail.Exception, match="the work started"):
        wc.main(argv)
    err = capsys.readouterr().err
    assert (
        "note: --pretrain pretrain.steps=50 is not used: every plant of --plants has a --checkpoint" in err
    ), err


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_an_experiment_of_another_plant_is_refused(script, checkpoints, no_work, capsys):
    start = warm(checkpoints) if script == "warmstart_compare" else ["--plants", "three_tank"]
    argv = [*start, "--steps", "5", "--experiments", "tts_nominal_staircase", "vdv_nominal_staircase"]
    err = refused(script, argv, capsys)
    assert err.endswith("error: --experiments ['vdv_nominal_staircase']: not of --plants ['three_tank']"), err


def test_the_script_itself_prints_one_error_line(checkpoints):
    """The one subprocess: ``__main__`` goes through ``run_script`` (no pretraining: a checkpoint)."""
    ckpt = checkpoints["three_tank"]
    res = subprocess.run(
        [sys.executable, "scripts/warmstart_compare.py", "controller.horizn=3", "--plants", "three_tank"]
        + ["--checkpoint", f"three_tank={ckpt}", *FAST["warmstart_compare"]],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"},
    )
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("error: controller.horizn: unknown key") and res.stderr.count("\n") == 1


@pytest.mark.parametrize("option", ["--experiments", "--plants"])
def test_an_override_taken_by_a_list_option_is_named_as_such(option, no_work, capsys):
    """``--experiments`` and ``--plants`` take every word after them, an override too."""
    argv = ["--plants", "three_tank", "--experiments", "tts_nominal_staircase", "--steps", "5"]
    argv = [*argv, option, "tts_nominal_staircase" if option == "--experiments" else "three_tank"]
    err = refused("warmstart_compare", [*argv, "controller.horizn=3"], capsys)
    assert "controller.horizn=3" in err and "give overrides before the options, or after --" in err, err
