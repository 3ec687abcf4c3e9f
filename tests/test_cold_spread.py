"""scripts/cold_spread.py: two cold starts side by side, the noise floor of the warm ÷ cold ratios.

References: the cold start a plain ``RKNNController`` of that seed draws, and the identity — the
same draw against itself on the same noise must give ratios of exactly 1.
"""

from __future__ import annotations

import pytest
import torch
from helpers import load_script

from rknn_torch.app.compose import compose_config
from rknn_torch.control import RKNNController
from rknn_torch.plants import make_plant


def _script():
    return load_script("cold_spread")


def test_the_other_draw_is_the_cold_start_a_controller_of_that_seed_draws():
    cs = _script()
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
    """On the noise staircase: a ratio of exactly 1 everywhere needs the two halves on the same
    noise and reference; another seed's centres must change something."""
    cs = _script()
    wc = cs._warmstart_compare()
    plant = make_plant("three_tank")
    same = cs.spread(wc, plant, "tts_noise_staircase", 0, 2, ["steps=40"])
    assert all(c == w for c, w, _ in same["early"].values()), same["early"]
    assert same["tracking"][0] == 1.0 and same["other"][0] == 1.0, (same["tracking"], same["other"])
    other = cs.spread(wc, plant, "tts_noise_staircase", 1, 2, ["steps=40"])
    assert other["tracking"][0] != 1.0 or other["other"][0] != 1.0, (other["tracking"], other["other"])


def test_seed_zero_is_refused_as_the_other_draw():
    with pytest.raises(SystemExit):
        _script().main(["--seeds", "0", "--plants", "three_tank"])
