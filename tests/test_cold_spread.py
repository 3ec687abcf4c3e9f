"""scripts/cold_spread.py: two cold starts side by side, the noise floor of the warm ÷ cold ratios.

References: the cold start a plain ``RKNNController`` of that seed draws, and the identity — the
same draw against itself on the same noise must give ratios of exactly 1.
"""

from __future__ import annotations

import re

import cold_spread as cs
import pytest
import torch

from rknn_torch.app.compose import compose_config
from rknn_torch.control import RKNNController
from rknn_torch.plants import make_plant


def test_the_other_draw_is_the_cold_start_a_controller_of_that_seed_draws():
    plain = compose_config(["plant=three_tank", "logger=none"])
    for seed in (0, 3):
        torch.testing.assert_close(
            cs.cold_theta(plain, 4, seed),
            RKNNController("three_tank", batch=4, seed=seed).theta,
            rtol=0,
            atol=0,
        )
    assert not torch.equal(cs.cold_theta(plain, 4, 0), cs.cold_theta(plain, 4, 3))


def test_the_same_draw_against_itself_is_exactly_even_and_another_is_not():
    """On the noise staircase, past its first set-point change (160 s): ratios of exactly 1 both
    ways need the two halves on the same noise and reference; another seed's centres must change
    something, and the second comparison is the first one reversed."""
    plant = make_plant("three_tank")
    for res in cs.spread(plant, "tts_noise_staircase", 0, 2, ["steps=200"]):
        assert all(c == w for c, w, _ in res["early"].values()), res["early"]
        assert res["switch"][0] == 1.0 and res["switch_all"][0] == 1.0, (res["switch"], res["switch_all"])
        assert res["tracking"][0] == 1.0 and res["other"][0] == 1.0, (res["tracking"], res["other"])
    fwd, bwd = cs.spread(plant, "tts_noise_staircase", 1, 2, ["steps=200"])
    assert fwd["switch"][0] != 1.0 or fwd["tracking"][0] != 1.0, (fwd["switch"], fwd["tracking"])
    assert fwd["switch_all"][0] != 1.0 or bwd["switch_all"][0] != 1.0, (fwd["switch_all"], bwd["switch_all"])
    for u in fwd["early"]:
        assert fwd["early"][u][:2] == bwd["early"][u][::-1][1:], (fwd["early"][u], bwd["early"][u])
    assert max(fwd["switch"][0], bwd["switch"][0]) >= 1.0  # the worst ratio each way: one is ≥ 1


def test_the_held_out_draw_against_itself_is_exactly_even():
    for res in cs.heldout_spread(make_plant("cstr"), 0, [], steps=15):
        assert all(c == w for c, w, _ in res["early"].values()), res["early"]
        assert res["tracking"][0] == 1.0, res["tracking"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seeds", "0"], r"--seeds: distinct seeds ≥ 1 \(0 is the reference draw\), got \[0\]"),
        (["--seeds", "2", "2"], r"--seeds: distinct seeds ≥ 1 .* got \[2, 2\]"),
        (["seed=3"], r"no seed override"),
        (["--plants", "cstr", "--experiments", "tts_nominal_staircase"], r"not of --plants \['cstr'\]"),
    ],
)
def test_a_bad_argument_is_refused_before_any_run(argv, message, capsys):
    fast = ["--steps", "1", "--no-heldout", "--batch", "1"]
    with pytest.raises(SystemExit) as exc:
        cs.main([*argv, *fast])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
