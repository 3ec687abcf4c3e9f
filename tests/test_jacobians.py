"""Jacobians of the RK model — both methods, the analytic stage recursions (the default) and
torch.func (the reference) — against the paper's own recursions (eqs. 32–36, 40–44, 50–55) and
against central finite differences.

The recursions are written out here in numpy, with hand-derived partial derivatives of
eqs. (77)–(78) and (81) — no autograd anywhere in the references. The paper writes the slopes
already multiplied by T_s: K_m = T_s f(·).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.func import jacfwd, jacrev, vmap

from rknn_torch.jacobians import (
    METHODS,
    batched_jacobian,
    output_jacobian,
    param_jacobian,
    prediction_sensitivity,
    state_jacobian,
)
from rknn_torch.model import RKModel
from rknn_torch.plants import ThreeTank, VanDeVusse

DT = torch.float64
RTOL = 1e-10


# ---- hand-written plants: f, ∂f/∂x, ∂f/∂u, ∂f/∂θ (one environment, numpy) -------------------
class TankNP:
    """Eqs. (77)–(78) with the smoothed flow s(d) = d (d² + ε²)^(-1/4) of the package's model."""

    names = ("az13", "az32", "az10", "az20", "az30", "A", "Sn", "g")
    meas = [0, 1]

    def __init__(self, p: np.ndarray, eps: float):
        self.p = dict(zip(self.names, p, strict=True))
        self.eps = eps

    def s(self, d):
        return d * (d * d + self.eps**2) ** -0.25

    def ds(self, d):
        r = d * d + self.eps**2
        return r**-0.25 - 0.5 * d * d * r**-1.25

    def _flows(self, x):
        h1, h2, h3 = x
        return self.s(h1 - h3), self.s(h3 - h2), self.s(h1), self.s(h2), self.s(h3)

    def f(self, x, u):
        P = self.p
        c = P["Sn"] * np.sqrt(2 * P["g"])
        s13, s32, s10, s20, s30 = self._flows(x)
        q13, q32, q10, q20, q30 = (
            P["az13"] * c * s13,
            P["az32"] * c * s32,
            P["az10"] * c * s10,
            P["az20"] * c * s20,
            P["az30"] * c * s30,
        )
        a = P["A"]
        return np.array([(u[0] - q13 - q10) / a, (u[1] + q32 - q20) / a, (q13 - q32 - q30) / a])

    def fx(self, x, u):
        P = self.p
        h1, h2, h3 = x
        c, a = P["Sn"] * np.sqrt(2 * P["g"]), P["A"]
        g13 = P["az13"] * c * self.ds(h1 - h3)
        g32 = P["az32"] * c * self.ds(h3 - h2)
        g10 = P["az10"] * c * self.ds(h1)
        g20 = P["az20"] * c * self.ds(h2)
        g30 = P["az30"] * c * self.ds(h3)
        return (
            np.array(
                [
                    [-g13 - g10, 0.0, g13],
                    [0.0, -g32 - g20, g32],
                    [g13, g32, -g13 - g32 - g30],
                ]
            )
            / a
        )

    def fu(self, x, u):
        return np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]) / self.p["A"]

    def ftheta(self, x, u, names):
        P = self.p
        c, a = P["Sn"] * np.sqrt(2 * P["g"]), P["A"]
        s13, s32, s10, s20, s30 = self._flows(x)
        flows_only = self.f(x, np.zeros(2)) * a  # the bracket of eq. (77) without u
        cols = {
            "az13": np.array([-s13, 0.0, s13]) * c / a,
            "az32": np.array([0.0, s32, -s32]) * c / a,
            "az10": np.array([-s10, 0.0, 0.0]) * c / a,
            "az20": np.array([0.0, -s20, 0.0]) * c / a,
            "az30": np.array([0.0, 0.0, -s30]) * c / a,
            "A": -self.f(x, u) / a,
            "Sn": flows_only / (a * P["Sn"]),
            "g": flows_only / (a * 2 * P["g"]),
        }
        return np.stack([cols[n] for n in names], axis=1)


class VdvNP:
    """Eq. (81); ∂r/∂T = r E / T²."""

    names = ("k10", "k20", "k30", "E1", "E2", "E3", "dH1", "dH2", "dH3", "C_A0", "T0", "rho", "Cp")
    meas = [1, 2]

    def __init__(self, p: np.ndarray):
        self.p = dict(zip(self.names, p, strict=True))

    def _rates(self, x):
        P = self.p
        ca, cb, t = x
        k1 = P["k10"] * np.exp(-P["E1"] / t)
        k2 = P["k20"] * np.exp(-P["E2"] / t)
        k3 = P["k30"] * np.exp(-P["E3"] / t)
        return k1, k2, k3, k1 * ca, k2 * cb, k3 * ca * ca

    def f(self, x, u):
        P = self.p
        ca, cb, t = x
        d, q = u
        _, _, _, r1, r2, r3 = self._rates(x)
        rcp = P["rho"] * P["Cp"]
        return np.array(
            [
                d * (P["C_A0"] - ca) - r1 - r3,
                -d * cb + r1 - r2,
                (-P["dH1"] * r1 - P["dH2"] * r2 - P["dH3"] * r3) / rcp + d * (P["T0"] - t) + q / rcp,
            ]
        )

    def fx(self, x, u):
        P = self.p
        ca, cb, t = x
        d = u[0]
        k1, k2, k3, r1, r2, r3 = self._rates(x)
        rcp = P["rho"] * P["Cp"]
        r1t, r2t, r3t = r1 * P["E1"] / t**2, r2 * P["E2"] / t**2, r3 * P["E3"] / t**2
        return np.array(
            [
                [-d - k1 - 2 * k3 * ca, 0.0, -r1t - r3t],
                [k1, -d - k2, r1t - r2t],
                [
                    (-P["dH1"] * k1 - P["dH3"] * 2 * k3 * ca) / rcp,
                    -P["dH2"] * k2 / rcp,
                    (-P["dH1"] * r1t - P["dH2"] * r2t - P["dH3"] * r3t) / rcp - d,
                ],
            ]
        )

    def fu(self, x, u):
        P = self.p
        ca, cb, t = x
        return np.array([[P["C_A0"] - ca, 0.0], [-cb, 0.0], [P["T0"] - t, 1.0 / (P["rho"] * P["Cp"])]])

    def ftheta(self, x, u, names):
        P = self.p
        d = u[0]
        _, _, _, r1, r2, r3 = self._rates(x)
        rcp = P["rho"] * P["Cp"]
        cols = {
            "k10": np.array([-r1, r1, -P["dH1"] * r1 / rcp]) / P["k10"],
            "k20": np.array([0.0, -r2, -P["dH2"] * r2 / rcp]) / P["k20"],
            "k30": np.array([-r3, 0.0, -P["dH3"] * r3 / rcp]) / P["k30"],
            "C_A0": np.array([d, 0.0, 0.0]),
            "T0": np.array([0.0, 0.0, d]),
        }
        return np.stack([cols[n] for n in names], axis=1)


# ---- the paper's recursions, written out ----------------------------------------------------
def _stages(pl, x, u, ts):
    """Stage points and slopes of eqs. (21)–(24): x_m where K_m = T_s f(x_m) is evaluated."""
    k1 = ts * pl.f(x, u)
    x2 = x + k1 / 2
    k2 = ts * pl.f(x2, u)
    x3 = x + k2 / 2
    k3 = ts * pl.f(x3, u)
    x4 = x + k3
    k4 = ts * pl.f(x4, u)
    return (x, x2, x3, x4), x + k1 / 6 + 2 * k2 / 6 + 2 * k3 / 6 + k4 / 6


def paper_state_jacobian(pl, x, u, ts):
    """Eqs. (32)–(36)."""
    (x1, x2, x3, x4), _ = _stages(pl, x, u, ts)
    eye = np.eye(len(x))
    dk1 = ts * pl.fx(x1, u)  # (33)
    dk2 = ts * pl.fx(x2, u) @ (eye + dk1 / 2)  # (34)
    dk3 = ts * pl.fx(x3, u) @ (eye + dk2 / 2)  # (35)
    dk4 = ts * pl.fx(x4, u) @ (eye + dk3)  # (36)
    return eye + dk1 / 6 + 2 * dk2 / 6 + 2 * dk3 / 6 + dk4 / 6  # (32)


def paper_param_sensitivity(pl, x, u, ts, names):
    """Eqs. (40)–(44), one step from a given x̂[n]: ∂x̂[n]/∂θ = 0 in (40)."""
    (x1, x2, x3, x4), _ = _stages(pl, x, u, ts)
    dk1 = ts * pl.ftheta(x1, u, names)  # (41)
    dk2 = ts * (pl.ftheta(x2, u, names) + 0.5 * pl.fx(x2, u) @ dk1)  # (42)
    dk3 = ts * (pl.ftheta(x3, u, names) + 0.5 * pl.fx(x3, u) @ dk2)  # (43)
    dk4 = ts * (pl.ftheta(x4, u, names) + pl.fx(x4, u) @ dk3)  # (44)
    return 0.0 + dk1 / 6 + 2 * dk2 / 6 + 2 * dk3 / 6 + dk4 / 6  # (40)


def paper_prediction_sensitivity(pl, x, u, ts, horizon):
    """Eqs. (50)–(55) with u[n] held over the horizon: ∂ŷ[n+k]/∂u[n], k = 1..K, (K, n_y, n_u)."""
    n_x, n_u = len(x), len(u)
    sens = np.zeros((n_x, n_u))  # ∂x̂[n]/∂u[n] = 0
    gx = np.eye(n_x)[pl.meas]  # g selects measured states; ∂g/∂u = 0
    out = []
    for _ in range(horizon):
        (x1, x2, x3, x4), x_next = _stages(pl, x, u, ts)
        dk1 = ts * (pl.fu(x1, u) + pl.fx(x1, u) @ sens)  # (52)
        dk2 = ts * (pl.fu(x2, u) + pl.fx(x2, u) @ (sens + dk1 / 2))  # (53)
        dk3 = ts * (pl.fu(x3, u) + pl.fx(x3, u) @ (sens + dk2 / 2))  # (54)
        dk4 = ts * (pl.fu(x4, u) + pl.fx(x4, u) @ (sens + dk3))  # (55)
        sens = sens + dk1 / 6 + 2 * dk2 / 6 + 2 * dk3 / 6 + dk4 / 6  # (51)
        out.append(gx @ sens)  # (50)
        x = x_next
    return np.stack(out)


# ---- operating points -----------------------------------------------------------------------
def tank_points(n=5, seed=0):
    """Levels in [0.05, 0.6] m, one state with h3 within 1e-5 m of h2 (inside the smoothing)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.05, 0.6, size=(n, 3))
    x[0] = [0.3, 0.15, 0.15 + 1e-5]
    u = rng.uniform(0.0, 1e-4, size=(n, 2))
    p = ThreeTank().nominal_params(n).numpy() * rng.uniform(0.8, 1.2, size=(n, 8))
    return x, u, p


def vdv_points(n=5, seed=1):
    rng = np.random.default_rng(seed)
    x = np.stack([rng.uniform(1.0, 2.5, n), rng.uniform(0.6, 1.2, n), rng.uniform(398.0, 412.0, n)], axis=1)
    # Kept where one RK4 step of T_s = 0.01 h is stable over the 5-step horizon: the fastest
    # eigenvalue ≈ -(F/V + k1(T) + 2 k3(T) C_A) must stay inside |h λ| ≤ 2.79 (see test_model.py).
    u = np.stack([rng.uniform(5.0, 60.0, n), rng.uniform(-1000.0, -100.0, n)], axis=1)
    # ±10 % on the parameters, but ±0.5 % on the activation energies E1–E3: exp(-E/T) with
    # E/T ≈ 24 turns 10 % on E into a factor 11 on the rates.
    spread = np.full(13, 0.1)
    spread[3:6] = 0.005
    p = VanDeVusse().nominal_params(n).numpy() * (1 + spread * rng.uniform(-1.0, 1.0, size=(n, 13)))
    return x, u, p


CASES = {
    "three_tank": (ThreeTank, tank_points, lambda p, plant: TankNP(p, plant.flow_eps)),
    "van_de_vusse": (VanDeVusse, vdv_points, lambda p, plant: VdvNP(p)),
}
THETAS = {
    "three_tank": [("az13",), ("az13", "az32", "az10", "az20", "az30"), ("A", "Sn", "g")],
    "van_de_vusse": [("C_A0",), ("k10", "k20", "k30", "C_A0", "T0")],
}


def _setup(case, substeps=1):
    cls, points, ref = CASES[case]
    plant = cls()
    x, u, p = points()
    model = RKModel(plant, substeps=substeps)
    return plant, model, x, u, p, [ref(p[b], plant) for b in range(len(x))]


def _assert_close_rel(got, ref, what, rtol=RTOL):
    """Entry-wise |got − ref| ≤ rtol · max|ref| per environment (Jacobians mix scales by design)."""
    for b in range(ref.shape[0]):
        scale = np.abs(ref[b]).max()
        err = np.abs(got[b] - ref[b]).max() / scale
        assert err <= rtol, f"{what}, environment {b}: expected relative error ≤ {rtol:.0e}, got {err:.2e}"


# ---- against the paper's recursions ---------------------------------------------------------
@pytest.mark.parametrize("case", sorted(CASES))
def test_hand_derivatives_of_f_agree_with_central_differences(case):
    # Guard for the references themselves: a wrong hand derivative would otherwise cancel out.
    plant, _, x, u, p, refs = _setup(case)
    for b, pl in enumerate(refs):
        for j in range(3):
            dx = 1e-6 * max(abs(x[b, j]), 1e-3)
            e = np.eye(3)[j] * dx
            fd = (pl.f(x[b] + e, u[b]) - pl.f(x[b] - e, u[b])) / (2 * dx)
            np.testing.assert_allclose(pl.fx(x[b], u[b])[:, j], fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
        fd = np.stack(
            [
                (pl.f(x[b], u[b] + du) - pl.f(x[b], u[b] - du)) / (2 * du[i])
                for i, du in enumerate(np.diag(u[b] * 1e-6))
            ],
            axis=1,
        )
        np.testing.assert_allclose(pl.fu(x[b], u[b]), fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())
        # and f itself is the package's f
        got = plant.f(
            torch.from_numpy(x[b : b + 1]), torch.from_numpy(u[b : b + 1]), torch.from_numpy(p[b : b + 1])
        )
        np.testing.assert_allclose(got.numpy()[0], pl.f(x[b], u[b]), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("method", METHODS)
def test_state_jacobian_equals_paper_eqs_32_to_36(case, method):
    plant, model, x, u, p, refs = _setup(case)
    a, x_next = state_jacobian(model, *(torch.from_numpy(v) for v in (x, u, p)), method=method)
    assert a.shape == (len(x), 3, 3)
    ref = np.stack([paper_state_jacobian(pl, x[b], u[b], plant.T_s) for b, pl in enumerate(refs)])
    _assert_close_rel(a.numpy(), ref, "A = ∂f̂/∂x")
    ref_next = np.stack([_stages(pl, x[b], u[b], plant.T_s)[1] for b, pl in enumerate(refs)])
    np.testing.assert_allclose(x_next.numpy(), ref_next, rtol=1e-12)


@pytest.mark.parametrize("case, names", [(c, n) for c in sorted(CASES) for n in THETAS[c]])
@pytest.mark.parametrize("method", METHODS)
def test_param_jacobian_equals_paper_eqs_40_to_44(case, names, method):
    plant, model, x, u, p, refs = _setup(case)
    idx = plant.param_index(list(names))
    dxdth, x_next = param_jacobian(model, *(torch.from_numpy(v) for v in (x, u, p)), idx, method=method)
    assert dxdth.shape == (len(x), 3, len(names))
    ref = np.stack([paper_param_sensitivity(pl, x[b], u[b], plant.T_s, names) for b, pl in enumerate(refs)])
    # column by column: parameters of very different sizes (k10 ~ 1e12 next to T0 ~ 400)
    for j, name in enumerate(names):
        _assert_close_rel(dxdth.numpy()[..., j], ref[..., j], f"∂x̂[n+1]/∂{name}")
    torch.testing.assert_close(x_next, model.step(*(torch.from_numpy(v) for v in (x, u, p))))


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("method", METHODS)
def test_prediction_sensitivity_equals_paper_eqs_50_to_55_over_5_steps(case, method):
    plant, model, x, u, p, refs = _setup(case)
    dydu, y_pred = prediction_sensitivity(
        model, *(torch.from_numpy(v) for v in (x, u, p)), horizon=5, method=method
    )
    assert dydu.shape == (len(x), 5, plant.n_y, plant.n_u) and y_pred.shape == (len(x), 5, plant.n_y)
    ref = np.stack([paper_prediction_sensitivity(pl, x[b], u[b], plant.T_s, 5) for b, pl in enumerate(refs)])
    for k in range(5):
        for r in range(plant.n_u):  # inputs of very different units: compare per input column
            _assert_close_rel(dydu.numpy()[:, k, :, r], ref[:, k, :, r], f"∂ŷ[n+{k + 1}]/∂u_{r + 1}[n]")
    torch.testing.assert_close(y_pred, model.rollout(*(torch.from_numpy(v) for v in (x, u, p)), 5)[1])


@pytest.mark.parametrize("method", METHODS)
def test_output_jacobian_selects_measured_states(method):
    for plant, meas in ((ThreeTank(), [0, 1]), (VanDeVusse(), [1, 2])):
        x, u = plant.steady_state(3)
        h, y = output_jacobian(RKModel(plant), x, u, method=method)
        torch.testing.assert_close(h, torch.eye(3, dtype=DT)[meas].expand(3, -1, -1), rtol=0, atol=0)
        torch.testing.assert_close(y, x[:, meas], rtol=0, atol=0)


def test_unknown_derivative_method_is_refused_naming_the_choices():
    plant = ThreeTank()
    x, u = plant.steady_state(1)
    with pytest.raises(ValueError, match="analytic.*autograd"):
        state_jacobian(RKModel(plant), x, u, plant.nominal_params(1), method="numeric")


@pytest.mark.parametrize("method", METHODS)
def test_state_jacobian_with_substeps_is_product_of_substep_recursions(method):
    # Two RK4 substeps of T_s/2: A = A(x_mid) · A(x), each from eqs. (32)–(36).
    plant, model, x, u, p, refs = _setup("van_de_vusse", substeps=2)
    a, _ = state_jacobian(model, *(torch.from_numpy(v) for v in (x, u, p)), method=method)
    h = plant.T_s / 2
    ref = []
    for b, pl in enumerate(refs):
        x_mid = _stages(pl, x[b], u[b], h)[1]
        ref.append(paper_state_jacobian(pl, x_mid, u[b], h) @ paper_state_jacobian(pl, x[b], u[b], h))
    _assert_close_rel(a.numpy(), np.stack(ref), "A with 2 substeps")


# ---- against central finite differences -----------------------------------------------------
def _central_diff(fn, v: np.ndarray, rel: float = 1e-6) -> np.ndarray:
    """∂fn/∂v for one environment, step rel·|v_j| (relative: the variables span 1e-5 to 1e12)."""
    cols = []
    for j in range(v.size):
        dv = rel * max(abs(v[j]), 1e-12)
        e = np.zeros_like(v)
        e[j] = dv
        cols.append((fn(v + e) - fn(v - e)) / (2 * dv))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("method", METHODS)
def test_all_three_jacobians_agree_with_central_finite_differences(case, method):
    plant, model, x, u, p, _ = _setup(case)
    names = THETAS[case][1]
    idx = plant.param_index(list(names))
    xt, ut, pt = (torch.from_numpy(v) for v in (x, u, p))
    a, _ = state_jacobian(model, xt, ut, pt, method=method)
    dth, _ = param_jacobian(model, xt, ut, pt, idx, method=method)
    dydu, _ = prediction_sensitivity(model, xt, ut, pt, 5, method=method)

    def step_np(xx, uu, pp):
        with torch.no_grad():
            return model.step(*(torch.from_numpy(np.asarray(v)[None]) for v in (xx, uu, pp)))[0].numpy()

    def rollout_y(uu, b):
        with torch.no_grad():
            args = (
                torch.from_numpy(x[b : b + 1]),
                torch.from_numpy(uu[None]),
                torch.from_numpy(p[b : b + 1]),
            )
            return model.rollout(*args, 5)[1][0].numpy()

    def with_theta(th, b):
        pp = p[b].copy()
        pp[idx] = th
        return pp

    # central differences with step 1e-6 relative: truncation ~1e-12·f''', rounding ~1e-10 ·|f|
    for b in range(len(x)):
        fd_a = _central_diff(lambda xx, b=b: step_np(xx, u[b], p[b]), x[b])
        _assert_close_rel(a.numpy()[b : b + 1], fd_a[None], "A vs finite differences", rtol=1e-6)
        fd_th = _central_diff(lambda th, b=b: step_np(x[b], u[b], with_theta(th, b)), p[b, idx])
        for j, name in enumerate(names):
            _assert_close_rel(dth.numpy()[b : b + 1, :, j], fd_th[None, :, j], f"∂x̂/∂{name} vs FD", rtol=1e-6)
        fd_y = _central_diff(lambda uu, b=b: rollout_y(uu, b), u[b])
        for r in range(plant.n_u):
            _assert_close_rel(dydu.numpy()[b : b + 1, ..., r], fd_y[None, ..., r], "∂ŷ/∂u vs FD", rtol=1e-6)


# ---- batched_jacobian -----------------------------------------------------------------------
W = torch.tensor([[0.3, -1.0, 0.5, 2.0], [1.5, 0.2, -0.7, 0.1], [-0.4, 0.9, 0.6, -1.2]], dtype=DT)


def single_fn(a: torch.Tensor) -> torch.Tensor:
    """One environment: (3,) -> (4,), nonlinear and coupling all inputs."""
    return torch.sin(a) @ W * a.sum() + (a**2) @ W


def batched_fn(a: torch.Tensor) -> torch.Tensor:
    return torch.sin(a) @ W * a.sum(-1, keepdim=True) + (a**2) @ W


def test_batched_jacobian_equals_vmap_jacrev_and_a_loop():
    a = torch.randn(6, 3, dtype=DT, generator=torch.Generator().manual_seed(0))
    jac, out = batched_jacobian(batched_fn, a)
    assert jac.shape == (6, 4, 3)
    torch.testing.assert_close(out, batched_fn(a), rtol=0, atol=0)
    torch.testing.assert_close(jac, vmap(jacrev(single_fn))(a), rtol=1e-14, atol=1e-14)
    for b in range(6):
        ref = torch.autograd.functional.jacobian(single_fn, a[b])
        torch.testing.assert_close(jac[b], ref, rtol=1e-14, atol=1e-14, msg=f"environment {b}")


def test_batched_jacobian_handles_multi_dimensional_inputs_and_outputs():
    # (B, 2, 3) -> (B, 5, 4): jac (B, 5, 4, 2, 3)
    a = torch.randn(3, 2, 3, dtype=DT, generator=torch.Generator().manual_seed(1))

    def single(m):  # (2, 3) -> (5, 4)
        v = batched_fn(m)  # (2, 4)
        return torch.cat([v, v**2, v.sum(0, keepdim=True)], dim=0)[:5]

    def batched(mm):
        return torch.stack([single(m) for m in mm.unbind(0)])

    jac, out = batched_jacobian(batched, a)
    assert jac.shape == (3, 5, 4, 2, 3) and out.shape == (3, 5, 4)
    for b in range(3):
        torch.testing.assert_close(
            jac[b], torch.autograd.functional.jacobian(single, a[b]), rtol=1e-14, atol=1e-14
        )


def test_float32_state_jacobian_is_float32_and_close_to_float64():
    plant, model, x, u, p, _ = _setup("three_tank")
    a64, _ = state_jacobian(model, *(torch.from_numpy(v) for v in (x, u, p)))
    a32, _ = state_jacobian(model, *(torch.from_numpy(v).float() for v in (x, u, p)))
    assert a32.dtype == torch.float32
    err = ((a32.double() - a64).abs().amax(dim=(1, 2)) / a64.abs().amax(dim=(1, 2))).max().item()
    assert err < 1e-5, f"expected float32 A within 1e-5 relative of float64, got {err:.2e}"


@pytest.mark.filterwarnings("ignore:.*torch.jit.script.* is deprecated:DeprecationWarning")  # torch-internal
@pytest.mark.parametrize("case", sorted(CASES))
def test_float32_forward_mode_jacobian_of_f_works_and_matches_reverse_mode(case):
    # The plants slice with kept dimensions to dodge a torch 2.13 forward-mode dtype bug for
    # float32 (pytorch#90065); this pins that vmap(jacfwd) keeps working.
    plant, _, x, u, p, _ = _setup(case)
    xt, ut, pt = (torch.from_numpy(v).float() for v in (x, u, p))

    def single(xx, uu, pp):
        return plant.f(xx[None], uu[None], pp[None])[0]

    fwd = vmap(jacfwd(single))(xt, ut, pt)
    rev = vmap(jacrev(single))(xt, ut, pt)
    assert fwd.dtype == torch.float32
    torch.testing.assert_close(fwd, rev, rtol=1e-5, atol=1e-6 * rev.abs().max().item())
