"""``scripts/scale_checkpoint.py`` / :func:`rknn_torch.checkpoint.scale_checkpoint`: a checkpoint
with some inputs' fitted laws weakened or held, which ``controller.init`` loads and says so.

The reference is the paper's RBF subnet written out by hand from the flat Θ in the order (68)
(w_r,i at r·S + i, ρ_i,j at R·S + i·N + j, raw widths last, σ = 1e-3 + softplus(s)), not the
library's layout code: the scaled input's RK slope is the factor times the source's, every other
input's is the source's.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import scale_checkpoint as sc
import torch

from rknn_torch.app.compose import compose_config
from rknn_torch.app.runner import adopt_init_network, build_simulation
from rknn_torch.checkpoint import read_controller, save_controller, scale_checkpoint
from rknn_torch.config import ConfigError
from rknn_torch.control import RKNNController
from rknn_torch.plants import make_plant

ROOT = Path(__file__).resolve().parents[1]


def fitted_checkpoint(
    tmp_path: Path,
    config: dict | None = None,
    name: str = "fit.pt",
    batch: int = 1,
    features: int | None = None,
) -> Path:
    """A CSTR checkpoint of its default network (a stand-in for a fit): a cold start's centres
    and widths, around the operating point, with random output weights (the first R·S of Θ, (68)),
    so that the network moves the inputs where the loop runs; ``batch`` environments' weights (a
    run's checkpoint holds one row per environment). ``features``: declare only that many."""
    plant = make_plant("cstr")
    ctrl = RKNNController(plant, batch=batch)
    S, R = ctrl.network.layout.S, plant.n_u
    theta = ctrl.theta.clone()
    gen = torch.Generator().manual_seed(5)
    theta[:, : R * S] = 0.3 * torch.randn(batch, R * S, generator=gen, dtype=torch.float64)
    names = ctrl.features.names[:features]
    return save_controller(
        tmp_path / name, theta, "cstr", names, plant.n_u, S, ctrl.config.controller.T_c, config
    )


def slopes_by_hand(theta: torch.Tensor, c: torch.Tensor, S: int, R: int) -> list[float]:
    """K_r = Σ_i w_r,i exp(−‖C − ρ_i‖² / σ_i²), eqs. (64)–(65), read off the flat Θ (68)."""
    t = theta.tolist()
    N = len(c)
    out = []
    for r in range(R):
        k = 0.0
        for i in range(S):
            w = t[r * S + i]
            d2 = sum((float(c[j]) - t[R * S + i * N + j]) ** 2 for j in range(N))
            sigma = 1e-3 + math.log1p(math.exp(t[R * S + S * N + i]))
            k += w * math.exp(-d2 / sigma**2)
        out.append(k)
    return out


def test_a_scaled_checkpoint_weakens_the_named_inputs_slope_and_keeps_the_rest(tmp_path, capsys):
    """Every environment's weights (a checkpoint of B = 2 rows), against eqs. (64)–(65) by hand;
    the source's pretraining summary, which describes the unscaled fit, moves to the record."""
    summary = {"verdict": "kept the fit", "warm_equals_cold": False}
    src = fitted_checkpoint(tmp_path, {"pretrain_summary": summary}, batch=2)
    out = tmp_path / "q.pt"
    assert sc.main([str(src), "--scale-inputs", "Q_dot=0.25", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"controller.init={out}" in printed and "Q_dot × 0.25" in printed
    ck0, ck = read_controller(src), read_controller(out)
    for key in ("plant", "features", "n_u", "neurons", "Z", "T_c", "prior", "with_prior"):
        assert ck[key] == ck0[key], key
    assert "pretrain_summary" not in ck["config"]
    assert ck["config"]["scaled_inputs"] == {
        "source": str(src.resolve()),
        "factors": {"Q_dot": 0.25},
        "source_summary": summary,
    }
    S, R = ck["neurons"], ck["n_u"]
    N = R + len(ck["features"])
    gen = torch.Generator().manual_seed(8)
    assert ck["theta"].shape == ck0["theta"].shape == (2, ck["Z"])
    assert not torch.equal(ck0["theta"][0], ck0["theta"][1])
    for env in range(2):
        rho = ck0["theta"][env, R * S : R * S + S * N].view(S, N)
        for i in range(S):  # near each centre, where the RBFs are not 0: the check can fail
            c = rho[i] + 0.05 * torch.randn(N, generator=gen, dtype=torch.float64)
            (kf0, kq0), (kf, kq) = (
                slopes_by_hand(ck0["theta"][env], c, S, R),
                slopes_by_hand(ck["theta"][env], c, S, R),
            )
            assert abs(kq0) > 1e-6
            assert kf == pytest.approx(kf0, rel=1e-14, abs=1e-300)
            assert kq == pytest.approx(0.25 * kq0, rel=1e-12)
    # the loaded controller's Θ0 is the scaled checkpoint's, every environment's
    ctrl = RKNNController.from_checkpoint(out, batch=2)
    assert torch.equal(ctrl.theta0, ck["theta"])


def test_a_held_input_is_held_by_the_run_that_loads_it_and_the_run_says_so(tmp_path, capsys):
    """``--hold-inputs F``: F's output weights exactly 0, so the network alone (LM and δu off)
    leaves F at u[n−1] on every step; scaling the written checkpoint again multiplies the factors
    and names the first source. The run that loads it says what the checkpoint holds."""
    src = fitted_checkpoint(tmp_path)
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    sc.main([str(src), "--scale-inputs", "Q_dot=0.5", "--out", str(a)])
    sc.main([str(a), "--scale-inputs", "Q_dot=0.5", "--hold-inputs", "F", "--out", str(b)])
    capsys.readouterr()
    assert read_controller(b)["config"]["scaled_inputs"] == {
        "source": str(src.resolve()),
        "factors": {"Q_dot": 0.25, "F": 0.0},
        "source_summary": None,
    }
    cfg = compose_config(
        [
            "experiment=cstr_nominal_staircase",
            "logger=none",
            f"controller.init={b}",
            "steps=30",
            "controller.correction=false",  # the network alone: no δu, no LM step, no retarget jump
            "controller.lm.epsilon=inf",
            "controller.lm.stall_rest_du=0",
            "controller.retarget.patience=0",
        ]
    )
    lines = adopt_init_network(cfg)
    assert any(
        f"{b} holds {src.resolve()}'s weights with the output weights of Q_dot × 0.25 and F held at u[n−1]"
        in ln
        for ln in lines
    ), lines
    sim = build_simulation(cfg)[0]
    traj = sim.run(30)
    u = traj.u[0]  # (T, n_u), physical
    assert torch.equal(u[1:, 0], u[:-1, 0]), "F held at u[n−1] by the network alone"
    assert bool((u[1:, 1] != u[:-1, 1]).any()), "Q̇ moves: the check can fail"


def test_a_scaling_that_would_mislead_or_lose_something_is_refused_and_writes_nothing(tmp_path):
    from test_prior import cstr_prior, save_prior

    src = fitted_checkpoint(tmp_path)
    out = tmp_path / "out.pt"
    cold = fitted_checkpoint(tmp_path, {"pretrain_summary": {"warm_equals_cold": True}}, "cold.pt")
    fewer = fitted_checkpoint(tmp_path, name="fewer.pt", features=-1)  # declares a feature fewer than Θ has
    ck = read_controller(src)
    other = save_controller(tmp_path / "other.pt", ck["theta"], "nope", ck["features"], 2, ck["neurons"], 1.0)
    scaled = scale_checkpoint(src, tmp_path / "scaled.pt", {"Q_dot": 0.5})
    refused = {  # why: (source, output, factors)
        "holds a prior law": (save_prior(tmp_path, cstr_prior(1.0)), out, {"F": 0.5}),
        "warm start = cold start": (cold, out, {"F": 0.5}),
        "change no weight": (src, out, {"F": 1.0}),
        "no input to scale": (src, out, {}),
        r"plant 'cstr' has no input 'u2'; inputs: \['F', 'Q_dot'\]": (src, out, {"u2": 0.5}),
        "is the source checkpoint": (src, src, {"F": 0.5}),
        "the factor of 'F' must be a finite number ≥ 0, got -1": (src, out, {"F": -1}),
        "the factor of 'F' must be a finite number ≥ 0, got nan": (src, out, {"F": math.nan}),
        r"Θ has \d+ weights, not the \d+ = S\(R \+ N \+ 1\)": (fewer, out, {"F": 0.5}),
        "a checkpoint of plant 'nope', which is not registered": (other, out, {"F": 0.5}),
        f"the output {src} is the unscaled checkpoint {scaled} was made from": (scaled, src, {"F": 0.5}),
    }
    before = src.read_bytes()
    for why, (path, target, factors) in refused.items():
        with pytest.raises(ConfigError, match=why):
            scale_checkpoint(path, target, factors, overwrite=True)
        assert not out.exists() and src.read_bytes() == before, why
    with pytest.raises(ConfigError, match=r"checkpoint of plant 'cstr', not 'three_tank'"):
        scale_checkpoint(src, out, {"u2": 0.5}, plant=make_plant("three_tank"))
    assert not out.exists()
    out.write_bytes(b"keep")
    with pytest.raises(ConfigError, match=r"exists: name another file, or pass --overwrite"):
        scale_checkpoint(src, out, {"F": 0.5})
    assert out.read_bytes() == b"keep"
    scale_checkpoint(src, out, {"F": 0.5}, overwrite=True)
    assert read_controller(out)["config"]["scaled_inputs"]["factors"] == {"F": 0.5}
    for bad in ("F", "F=-1", "F=nan", "=0.5"):
        with pytest.raises(
            ConfigError, match=r"--scale-inputs: expected INPUT=FACTOR with a finite FACTOR ≥ 0"
        ):
            sc.main([str(src), "--scale-inputs", bad, "--out", str(tmp_path / "x.pt")])
    # as a command: one error line, status 2, no traceback
    res = subprocess.run(
        [
            sys.executable,
            "scripts/scale_checkpoint.py",
            str(src),
            "--scale-inputs",
            "Q=0.5",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().startswith("error: scale_checkpoint:") and "no input 'Q'" in res.stderr


@pytest.mark.slow
def test_warmstart_compare_of_a_scaled_checkpoint_is_its_scale_inputs_of_the_source(tmp_path, capsys):
    """The written checkpoint is the warm half that ``warmstart_compare.py --scale-inputs``
    measures: the same table, to the digit, unlike the unscaled source's, and a note that names
    what the checkpoint holds."""
    import warmstart_compare as wc

    src = fitted_checkpoint(tmp_path)
    out = tmp_path / "q.pt"
    scale_checkpoint(src, out, {"Q_dot": 0.25})
    common = ["--plants", "cstr", "--experiments", "cstr_nominal_staircase", "--steps", "10", "--batch", "2"]
    tables = []
    for extra in (
        ["--checkpoint", f"cstr={src}", "--scale-inputs", "Q_dot=0.25"],
        ["--checkpoint", f"cstr={out}"],
        ["--checkpoint", f"cstr={src}"],
    ):
        md = tmp_path / "t.md"
        wc.main([*common, "--no-limit", *extra, "--out", str(md)])
        tables.append(md.read_text())
    capsys.readouterr()
    rows = [[ln for ln in t.splitlines() if ln.startswith(("| cstr", "- cstr: frozen"))] for t in tables]
    assert len(rows[0]) == 3 and rows[0] == rows[1] and rows[2] != rows[0]
    assert (
        f"- cstr: the checkpoint holds {src.resolve()}'s weights with the output weights of Q_dot × 0.25"
        in tables[1]
    )
