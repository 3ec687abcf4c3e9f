"""The RK-NN controller in closed loop (paper section 4.3): tracking, batch independence,
reproducibility, noise streams, sync-freedom.

The runs are short — 200 steps of the three tanks (T_s = 1 s), 150 of Van de Vusse (T_s = 0.01 h),
25 for the batch-independence checks — so the file stays fast. Tolerances are stated beside the
errors measured when they were set.
"""

from __future__ import annotations

import pytest
import torch
from helpers import closed_loop
from scipy import stats
from torch.utils._python_dispatch import TorchDispatchMode

from rknn_torch.config import ControllerConfig, LMConfig, ModelConfig, RKNNConfig
from rknn_torch.control.rbf import SIGMA_MIN
from rknn_torch.noise import counter_normal
from rknn_torch.scenarios import Case, Constant, SinusoidalLaw, Staircase

DT = torch.float64
FIELDS = ("y", "y_meas", "u", "u_nn", "du", "F", "mu", "theta", "theta_hat", "x", "x_hat")


def assert_sane(tr, plant) -> None:
    """Every recorded value finite, the applied u* inside the input bounds, no fault counted."""
    for name in FIELDS:
        v = getattr(tr, name)
        assert bool(torch.isfinite(v).all()), f"expected every value of trajectory.{name} to be finite"
    lo = torch.tensor(plant.u_min, dtype=DT)
    hi = torch.tensor(plant.u_max, dtype=DT)
    assert bool((tr.u >= lo).all() and (tr.u <= hi).all()), (
        f"expected u* within [{plant.u_min}, {plant.u_max}], got range "
        f"[{tr.u.amin((0, 1)).tolist()}, {tr.u.amax((0, 1)).tolist()}]"
    )
    assert tr.counters["nonfinite_steps"].sum().item() == 0, "expected no step with a non-finite control"


# ---- tracking -------------------------------------------------------------------------------
def test_three_tank_closed_loop_tracks_a_constant_reference_off_the_initial_steady_state():
    # start at the steady state h = (0.2, 0.15, 0.143) m; reference (0.25, 0.2) m: a 5 cm step
    loop = closed_loop("three_tank", Case(), Constant((0.25, 0.2)))
    tr = loop.run(200)
    assert_sane(tr, loop.plant)
    err = (tr.y[0] - tr.r[0]).abs()
    assert float(err[0].min()) > 0.04, "the run should start 5 cm away from the reference"
    # measured: max |y − r| over steps 150–199 = (8.3e-8, 2.6e-7) m; tolerance 1e-5 m (0.02 % of the step)
    tail = err[150:].amax(0)
    assert bool((tail < 1e-5).all()), f"expected |y − r| < 1e-5 m over the last 50 s, got {tail.tolist()} m"


def test_three_tank_closed_loop_follows_a_staircase_reference():
    # r1: 0.25 m, then 0.22 m from t = 100 s; r2 = 0.2 m throughout
    ref = Staircase(times=(0.0, 100.0), levels=((0.25, 0.22), (0.2,)))
    loop = closed_loop("three_tank", Case(), ref)
    tr = loop.run(200)
    assert_sane(tr, loop.plant)
    err = (tr.y[0] - tr.r[0]).abs()
    K = loop.controller.config.controller.horizon
    # with controller.preview = True the prediction sees the switch K steps early; judging the first
    # stretch only up to 100 − K keeps the test valid for either setting (default: preview off).
    # measured: steps 70–94 max (9.5e-6, 1.9e-5) m; steps 170–199 max (1.9e-6, 2.6e-6) m; tolerance 1e-4 m
    for a, b in ((70, 100 - K), (170, 200)):
        worst = err[a:b].amax(0)
        assert bool((worst < 1e-4).all()), (
            f"expected |y − r| < 1e-4 m over steps {a}–{b - 1}, got {worst.tolist()}"
        )


def test_van_de_vusse_closed_loop_tracks_a_constant_reference_off_the_initial_steady_state():
    # start at C_B = 0.95 mol/l, T = 407.25 K; reference C_B = 1.0 mol/l, T = 407.25 K
    loop = closed_loop("van_de_vusse", Case(), Constant((1.0, 407.25)))
    tr = loop.run(150)
    assert_sane(tr, loop.plant)
    err = (tr.y[0] - tr.r[0]).abs()
    assert float(err[0, 0]) > 0.04, "the run should start 0.05 mol/l away from the C_B reference"
    # measured: max over steps 100–149 = (1.1e-14 mol/l, 5.7e-13 K) (the nominal model is exact);
    # steps 50–149: (4.5e-8 mol/l, 5.7e-7 K). Tolerance 1e-5 mol/l and 1e-4 K over steps 100–149.
    tail = err[100:].amax(0)
    assert float(tail[0]) < 1e-5 and float(tail[1]) < 1e-4, (
        f"expected |C_B − r| < 1e-5 mol/l and |T − r| < 1e-4 K over the last 0.5 h, got {tail.tolist()}"
    )


def test_van_de_vusse_network_stays_alive_after_the_transient():
    """The paper's claim that the network takes over from δu needs a live RBF layer.

    Regression: with an absolute μ0 = 1e-2 the early Van de Vusse LM steps were near Gauss–Newton
    (‖J_m‖ ≈ 50–340 in scaled units); by step 7 both widths hit σ_min, ∂u/∂Θ ≡ 0 and the network
    was dead. The relative damping (μ·trace(JᵀJ)/Z, ``LMConfig.damping``) fixed it.
    """
    loop = closed_loop("van_de_vusse", Case(), Constant((1.0, 407.25)))
    tr = loop.run(30)
    _, _, sigma = loop.controller.network.layout.split(tr.theta[0, -1:])
    assert float(sigma.min()) > 10 * SIGMA_MIN, f"expected RBF widths well above σ_min, got {sigma.tolist()}"
    rejected = tr.counters["lm_rejected"].item()
    assert rejected < 15, f"expected most LM steps accepted, {rejected} of 30 rejected"


# ---- batch independence ---------------------------------------------------------------------
NOISE_CASES = {
    "three_tank": (Case(name="noise", noise_std=(0.05, 0.05)), Constant((0.25, 0.2))),
    # noise plus the uncertain feed concentration with the estimator on: covers the EKF, the
    # estimator and the LM per environment
    "van_de_vusse": (
        Case(
            name="uncertain",
            noise_std=(0.01, 0.001),
            param_laws={"C_A0": SinusoidalLaw(5.0, 0.5, 10.0)},
            estimate=("C_A0",),
        ),
        Constant((0.95, 408.0)),
    ),
}


@pytest.mark.parametrize("plant", sorted(NOISE_CASES))
def test_environment_i_of_a_batch_equals_a_single_run_with_env_id_i(plant):
    """Environment i's trajectory must not depend on B: its noise (counter-based, by env id) and its
    initial weights Θ0 (drawn per env id, not from one generator over the whole batch) are
    functions of its id. Measured: identical to the last bit."""
    case, ref = NOISE_CASES[plant]
    steps = 25
    batch = closed_loop(plant, case, ref, batch=3, seed=11)
    theta0 = batch.controller.theta.clone()
    tr3 = batch.run(steps)
    for i in range(3):
        single = closed_loop(plant, case, ref, batch=1, seed=11, env_ids=torch.tensor([i]))
        torch.testing.assert_close(
            single.controller.theta[0],
            theta0[i],
            rtol=0,
            atol=1e-12,
            msg=f"env {i}: Θ0 should not depend on B",
        )
        tr1 = single.run(steps)
        for name in FIELDS:
            torch.testing.assert_close(
                getattr(tr1, name)[0],
                getattr(tr3, name)[i],
                rtol=1e-10,
                atol=1e-10,
                msg=lambda m, name=name, i=i: f"env {i}: trajectory.{name} of B = 1 should equal B = 3; {m}",
            )
    # the environments really differ (different noise), so the comparison is not vacuous
    assert not torch.equal(tr3.y_meas[0], tr3.y_meas[1]), "different env ids should see different noise"


# ---- reproducibility ------------------------------------------------------------------------
def test_same_seed_gives_the_same_run_and_another_seed_a_different_one():
    case, ref = NOISE_CASES["three_tank"]

    def run(seed: int):
        return closed_loop("three_tank", case, ref, batch=2, seed=seed).run(15)

    a, b, c = run(3), run(3), run(4)
    for name in FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name)), (
            f"same seed: trajectory.{name} should be bitwise equal"
        )
    assert not torch.allclose(a.y_meas, c.y_meas), "another seed should draw other measurement noise"
    assert not torch.allclose(a.y, c.y), "another seed should give another closed-loop trajectory"


# ---- counter-based noise --------------------------------------------------------------------
def test_counter_normal_draw_of_an_environment_does_not_depend_on_the_batch():
    ids = torch.arange(7)
    full = counter_normal(5, ids, step=12, dim=3, stream=1)
    for i in range(7):
        one = counter_normal(5, torch.tensor([i]), step=12, dim=3, stream=1)
        assert torch.equal(one[0], full[i]), f"env {i}: draw should be the same alone and in a batch of 7"
    perm = torch.tensor([6, 2, 0])
    assert torch.equal(counter_normal(5, perm, 12, 3, stream=1), full[perm]), (
        "draws follow the env id, not the row"
    )
    for other in (
        counter_normal(6, ids, 12, 3, stream=1),
        counter_normal(5, ids, 13, 3, stream=1),
        counter_normal(5, ids, 12, 3, stream=2),
    ):
        assert not torch.allclose(other, full), "seed, step and stream should each change the draw"


@pytest.mark.parametrize("axis", ["environments", "channels", "steps"])
def test_counter_normal_is_standard_normal_over_1e5_draws(axis):
    n = 100_000
    if axis == "environments":
        z = counter_normal(0, torch.arange(n), step=3, dim=1).flatten()
    elif axis == "channels":
        z = counter_normal(0, torch.tensor([42]), step=3, dim=n).flatten()
    else:
        z = torch.cat(
            [counter_normal(0, torch.arange(100), step=k, dim=1).flatten() for k in range(n // 100)]
        )
    assert z.dtype == DT and z.numel() == n
    x = z.numpy()
    # 5-sigma bounds on the sample mean (σ/√n = 3.2e-3) and std (≈ σ/√(2n) = 2.2e-3)
    assert abs(x.mean()) < 5 / n**0.5, f"expected mean ≈ 0 over {axis}, got {x.mean():.2e}"
    assert abs(x.std() - 1) < 5 / (2 * n) ** 0.5, f"expected std ≈ 1 over {axis}, got {x.std():.4f}"
    p = stats.kstest(x, "norm").pvalue
    assert p > 1e-3, f"expected a standard normal over {axis} (Kolmogorov–Smirnov), p = {p:.2e}"
    assert abs(stats.pearsonr(x[:-1], x[1:]).statistic) < 5 / n**0.5, (
        "consecutive draws should be uncorrelated"
    )


@pytest.mark.parametrize(
    ("plant", "case", "ref", "steps"),
    [
        ("three_tank", Case(name="noise", noise_std=(0.05, 0.05)), (0.25, 0.2), 60),
        (
            "van_de_vusse",
            Case(name="uncertain", param_laws={"C_A0": SinusoidalLaw(5.0, 0.5, 10.0)}, estimate=("C_A0",)),
            (1.0, 408.0),
            20,
        ),
    ],
)
def test_analytic_and_torch_func_derivatives_give_the_same_closed_loop(plant, case, ref, steps):
    """``model.derivatives``: the analytic recursions (A, ∂x̂/∂θ, J_m, G) and torch.func drive the
    same loop — EKF, estimator, δu and LM — to the same trajectory up to rounding.

    The Van de Vusse loop amplifies rounding (measured: u differs by 1e-13 at step 1, 9e-12 at
    step 8, and the weights visibly from step ~25 — the near-Gauss–Newton LM there is sensitive),
    so it is compared over its first 20 steps; the three tanks stay within 1e-8 over 60."""
    import dataclasses

    out = {}
    for method in ("analytic", "autograd"):
        cfg = RKNNConfig(model=ModelConfig(derivatives=method))
        out[method] = closed_loop(plant, case, Constant(ref), cfg, batch=2).run(steps)
    a, b = out["analytic"], out["autograd"]
    for name in ("u", "y", "x_hat", "theta", "theta_hat", "du"):
        va, vb = getattr(a, name), getattr(b, name)
        if va.numel() == 0:  # no estimated parameter in this case
            continue
        scale = vb.abs().amax(dim=(0, 1)).clamp_min(1e-30)
        err = float(((va - vb).abs() / scale).max())
        assert err < 1e-8, f"{plant}: {name} differs by {err:.1e} (relative to its range)"
    assert dataclasses.asdict(ModelConfig())["derivatives"] == "analytic", "analytic is the default"


# ---- no host-device synchronisation in a step -----------------------------------------------
# The aten ops that copy a value back to the host (what .item(), bool(tensor), nonzero and
# boolean-mask indexing dispatch to): on a GPU each one stalls the loop until the queue drains.
_SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "equal", "is_nonzero", "unique", "_unique2"}


class _SyncSpy(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.hits: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket.__name__ in _SYNC_OPS:
            self.hits.append(str(func))
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("rest_du", [0.0, 1e-6], ids=["stall-restart", "stall-rest-du"])
@pytest.mark.parametrize("plant", sorted(NOISE_CASES))
def test_a_step_reads_no_value_back_to_the_host(plant, rest_du):
    """No host-device syncs in a step, so device=cuda runs it without stalls. Checked on the CPU
    through the dispatcher: a step (EKF, estimator, features, δu, LM with its stall restart — and
    with ``lm.stall_rest_du`` on, its stall-at-rest branch — guards, a NaN reading and an actuator
    fault, the true plant) dispatches none of the ops that read a value back."""
    case, ref = NOISE_CASES[plant]
    faults = [
        {"kind": "nan", "start": 2, "length": 2, "envs": (1,)},
        {"kind": "stuck", "start": 3, "length": 2, "channel": 0},
    ]
    cfg = RKNNConfig(controller=ControllerConfig(lm=LMConfig(stall_rest_du=rest_du)))
    loop = closed_loop(plant, case, ref, cfg, batch=3, seed=5, faults=faults)
    r_grid = loop.reference_grid(8)
    loop.step(r_grid, {})  # the first step has its own set-up
    with _SyncSpy() as spy:
        for _ in range(5):
            loop.step(r_grid, {})
    assert spy.hits == [], f"{plant}: a step read values back to the host: {sorted(set(spy.hits))}"
    assert int(loop.controller.meas_faults.sum()) > 0, (
        "the NaN reading should have been seen (the test covers it)"
    )
