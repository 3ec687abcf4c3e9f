"""Van de Vusse reactor (paper section 5.2, eq. 81, Table 2).

Description
    A continuous stirred-tank reactor with the reactions A → B → C and 2A → D. The product
    concentration C_B and the reactor temperature T are measured and controlled through the
    dilution rate F/V and the heat removal Q. Non-minimum-phase, strongly coupled.

State (n_x = 3)

    | Num | State | Unit  | Description                 |
    |-----|-------|-------|-----------------------------|
    | 0   | C_A   | mol/l | concentration of A          |
    | 1   | C_B   | mol/l | concentration of B          |
    | 2   | T     | K     | reactor temperature         |

Inputs (n_u = 2)

    | Num | Input | Unit      | Min   | Max |
    |-----|-------|-----------|-------|-----|
    | 0   | F/V   | 1/h       | 0     | 500 |
    | 1   | Q     | kJ/(l·h)  | −1000 | 0   |

Outputs (n_y = 2): y1 = C_B [mol/l], y2 = T [K].

Parameters (Table 2; order of ``p``)

    | Num | Name | Value     | Unit     | Description                      | Estimable |
    |-----|------|-----------|----------|----------------------------------|-----------|
    | 0   | k10  | 1.287e12  | 1/h      | collision factor, reaction 1     | yes       |
    | 1   | k20  | 1.287e12  | 1/h      | collision factor, reaction 2     | yes       |
    | 2   | k30  | 9.043e9   | l/(mol·h)| collision factor, reaction 3     | yes       |
    | 3   | E1   | 9758.3    | K        | activation energy (÷ R), reaction 1 | no     |
    | 4   | E2   | 9758.3    | K        | activation energy (÷ R), reaction 2 | no     |
    | 5   | E3   | 8560.0    | K        | activation energy (÷ R), reaction 3 | no     |
    | 6   | dH1  | 4.2       | kJ/mol   | reaction enthalpy 1              | no        |
    | 7   | dH2  | −11.0     | kJ/mol   | reaction enthalpy 2              | no        |
    | 8   | dH3  | −41.85    | kJ/mol   | reaction enthalpy 3              | no        |
    | 9   | C_A0 | 5.0       | mol/l    | feed concentration of A          | yes       |
    | 10  | T0   | 403.15    | K        | feed temperature                 | yes       |
    | 11  | rho  | 0.9342    | kg/l     | density                          | no        |
    | 12  | Cp   | 3.01      | kJ/(kg·K)| heat capacity                    | no        |

    (Table 2 also lists V = 10 l; it does not enter eq. (81), whose input is F/V.)

Steady state (default initial state)
    C_B = 0.95 mol/l, T = 407.25 K → C_A = 1.37759 mol/l, held by F/V = 22.7279 1/h and
    Q = −507.807 kJ/(l·h) (solved from eq. 81 with Table 2; the test suite re-solves it).

Time unit: hours, T_s = 0.01 h.

Stiffness and the model's substeps (measured; ``model_substeps = 3``)
    The fastest decaying eigenvalue of ∂f/∂x is ≈ −(F/V + k1 + 2 k3 C_A): at the operating
    points (F/V ≈ 20–30 1/h) one RK4 step of T_s = 0.01 h — the paper's model — is ample, but at
    the input bound F/V = 500 1/h it is |λ| T_s ≈ 5–8, beyond RK4's real-axis limit 2.79, and the
    prediction diverges: a controller driven there (a large simultaneous step of both outputs
    from the documented steady state) sees a non-finite objective for good. Over the reachable
    states C_A ∈ [0, 5] mol/l, C_B ∈ [0, 1.5] mol/l, T ∈ [380, 430] K at every corner of the
    input box the largest |λ| is 788 1/h (|λ| T_s = 7.9); the RK4 stability factor max |R(λ h)|
    is 103 (1 step), 4.7 (2), 1.000 (3): hence three substeps (h = T_s/3), the fewest that are
    stable, for 3× the model's cost. ``tests/test_model.py`` checks the bound at the corners of
    the input box and that a 5-step prediction at F/V = 500 1/h stays finite and accurate.

Guard (a decision; the paper is silent)
    The Arrhenius factors ``exp(−E/T)`` overflow for T ≤ 0 (a diverging estimate can get
    there). The rates use ``T_safe = max(T, T_floor)`` with ``T_floor = 200 K``, far below any
    operating point, so every value and gradient stays finite.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..ops import baddbmm
from .base import HeldDynamics, Plant, Signal
from .registry import register_plant


@dataclass(frozen=True)
class VanDeVusseParams:
    k10: float = 1.287e12  # 1/h
    k20: float = 1.287e12  # 1/h
    k30: float = 9.043e9  # l/(mol h)
    E1: float = 9758.3  # K
    E2: float = 9758.3  # K
    E3: float = 8560.0  # K
    dH1: float = 4.2  # kJ/mol
    dH2: float = -11.0  # kJ/mol
    dH3: float = -41.85  # kJ/mol
    C_A0: float = 5.0  # mol/l
    T0: float = 403.15  # K
    rho: float = 0.9342  # kg/l
    Cp: float = 3.01  # kJ/(kg K)


@register_plant
class VanDeVusse(Plant):
    name = "van_de_vusse"
    states = (
        Signal("C_A", "mol/l", "concentration of A"),
        Signal("C_B", "mol/l", "concentration of B"),
        Signal("T", "K", "reactor temperature"),
    )
    inputs = (Signal("F/V", "1/h", "dilution rate"), Signal("Q", "kJ/(l h)", "heat added"))
    outputs = (Signal("C_B", "mol/l", "concentration of B"), Signal("T", "K", "temperature"))
    params = (
        Signal("k10", "1/h", "collision factor, reaction 1"),
        Signal("k20", "1/h", "collision factor, reaction 2"),
        Signal("k30", "l/(mol h)", "collision factor, reaction 3"),
        Signal("E1", "K", "activation energy / R, reaction 1"),
        Signal("E2", "K", "activation energy / R, reaction 2"),
        Signal("E3", "K", "activation energy / R, reaction 3"),
        Signal("dH1", "kJ/mol", "reaction enthalpy 1"),
        Signal("dH2", "kJ/mol", "reaction enthalpy 2"),
        Signal("dH3", "kJ/mol", "reaction enthalpy 3"),
        Signal("C_A0", "mol/l", "feed concentration of A"),
        Signal("T0", "K", "feed temperature"),
        Signal("rho", "kg/l", "density"),
        Signal("Cp", "kJ/(kg K)", "heat capacity"),
    )
    nominal = VanDeVusseParams()
    estimable = ("k10", "k20", "k30", "C_A0", "T0")
    param_bounds = {
        "k10": (1e11, 1e13),
        "k20": (1e11, 1e13),
        "k30": (1e9, 1e11),
        "C_A0": (0.5, 10.0),  # mol/l
        "T0": (273.15, 473.15),  # K
    }
    u_min = (0.0, -1000.0)
    u_max = (500.0, 0.0)
    x_min = (0.0, 0.0, None)
    x_max = (None, None, None)
    T_s = 0.01
    time_unit = "h"
    # Controller coordinates: C_B in tenths of mol/l, T in kelvin, around the operating point.
    y_offset = (0.95, 407.25)
    y_scale = (0.1, 1.0)
    x0 = (1.3775924344848713, 0.95, 407.25)
    u0 = (22.72793544935542, -507.8067540928104)

    output_states = (1, 2)
    features = ("y1", "y2", "de1", "d2e1", "de2", "d2e2")  # the paper's Ω[n] (section 5)
    model_substeps = 3  # one RK4 step of T_s is unstable at F/V = 500 1/h (module docstring)
    # the K = 5 objective parks on the high-dilution branch or against a bound after simultaneous
    # steps; jumping to the model's steady input lifts the stress study from 62 % to 99.2 %
    # (rknn_torch/control/retarget.py, docs/robustness.md)
    retarget_patience = 3
    # the unclamped prediction of the network's input outside the box diverged 16 times in the
    # stress study, in the first steps after a set-point change; clamped to 5 % outside the box,
    # never (docs/robustness.md)
    prediction_margin = 0.05
    # the box random set-points are drawn from (the stress study keeps those whose steady state has
    # every input ≥ 5 % of its range inside its bounds: F/V's range is 20× its operating values, so
    # that leaves C_B ≳ 0.95 mol/l, T ≈ 405–413 K; above T ≈ 415 K no Q ≤ 0 holds the temperature)
    operating_range = ((0.9, 1.05), (400.0, 415.0))

    T_floor = 200.0  # K, see the module docstring

    def f(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Eq. (81): ``d(C_A, C_B, T)/dt (B, 3)`` in mol/(l·h), mol/(l·h), K/h.

        dC_A/dt = F/V (C_A0 − C_A) − r1 − r3,     dC_B/dt = −F/V C_B + r1 − r2
        dT/dt   = (−ΔH1 r1 − ΔH2 r2 − ΔH3 r3 + Q)/(ρ C_p) + F/V (T0 − T)
        r1 = k1 C_A, r2 = k2 C_B, r3 = k3 C_A²,   k_i = k_i0 exp(−E_i / T)

        evaluated in the matrix form of :class:`HeldVanDeVusse` (the tests compare it with the
        equations written out).
        """
        return HeldVanDeVusse(self, u, p).f(x)

    def f_jac(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Eq. (81) with hand-derived partials (see :meth:`Plant.f_jac` and :class:`HeldVanDeVusse`)."""
        return HeldVanDeVusse(self, u, p).f_jac(x, wrt)

    def hold(self, u: torch.Tensor, p: torch.Tensor) -> HeldVanDeVusse:
        """The dynamics with u and p held, their parameter terms computed once (:class:`HeldVanDeVusse`)."""
        return HeldVanDeVusse(self, u, p)

    def casadi_rhs(self, x, u, p, ca):
        """Eq. (81) as a CasADi expression (``x, u, p`` CasADi vectors in the order of the class;
        ``ca`` the casadi module) — for the do-mpc reference; the same T guard as :meth:`f`."""
        ca_, cb, temp = x[0], x[1], x[2]
        k10, k20, k30, e1, e2, e3, dh1, dh2, dh3, ca0, t0, rho, cp = (p[i] for i in range(13))
        dil, heat = u[0], u[1]
        t_safe = ca.fmax(temp, self.T_floor)
        r1 = k10 * ca.exp(-e1 / t_safe) * ca_
        r2 = k20 * ca.exp(-e2 / t_safe) * cb
        r3 = k30 * ca.exp(-e3 / t_safe) * ca_ * ca_
        rcp = rho * cp
        return ca.vertcat(
            dil * (ca0 - ca_) - r1 - r3,
            -dil * cb + r1 - r2,
            (r1 * (-dh1) + r2 * (-dh2) + r3 * (-dh3)) / rcp + dil * (t0 - temp) + heat / rcp,
        )

    def g(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Measured ``(C_B, T)``: ``(B, 2)``."""
        return x[:, 1:3].clone()  # a copy: writing into y must never touch the state


class HeldVanDeVusse(HeldDynamics):
    """Eq. (81) with the inputs and the parameters held (see :class:`HeldDynamics`).

    With the rates r = (k1 C_A, k2 C_B, k3 C_A²), k_i = k_i0 exp(−E_i/T), the feed x_in =
    (C_A0, 0, T0) and ρc = ρ C_p, eq. (81) is

        f = F/V (x_in − x) + (0, 0, Q/ρc) + Wᵀ r,     W = [[−1,  1, −ΔH1/ρc],
                                                           [ 0, −1, −ΔH2/ρc],
                                                           [−1,  0, −ΔH3/ρc]]

    (row i of W: where rate i goes). The constructor computes what depends on u and p only — W,
    x_in, Q/ρc, −E — and every stage evaluates the rates and

        ∂f/∂x = Wᵀ ∂r/∂x − F/V I,   ∂r/∂x = [[k1, 0, k1' C_A], [0, k2, k2' C_B], [2 k3 C_A, 0, k3' C_A²]]
        ∂f/∂(F/V, Q) = [x_in − x | (0, 0, 1/ρc)]

    with k_i' = ∂k_i/∂T = k_i E_i/T², and ∂f/∂p column by column. The T guard (``T_floor``) is a
    clamp: where it is active the rates do not depend on T (k_i' = 0), as autograd of f gives.
    ``f`` and ``f_jac`` share one op sequence for f (bit-identical values: the LM's gain ratio
    compares F from both).
    """

    def __init__(self, plant: VanDeVusse, u: torch.Tensor, p: torch.Tensor) -> None:
        super().__init__(plant, u, p)
        self.t_floor = plant.T_floor
        zero = torch.zeros_like(p[:, 0:1])
        self.k0, self.e, self.neg_e, self.dh = p[:, 0:3], p[:, 3:6], -p[:, 3:6], p[:, 6:9]
        self.rcp = p[:, 11:12] * p[:, 12:13]  # ρ C_p
        self.dil = u[:, 0:1]
        self.feed = torch.cat([p[:, 9:10], zero, p[:, 10:11]], dim=1)  # x_in
        self.heat = torch.cat([zero, zero, u[:, 1:2] / self.rcp], dim=1)  # Q/ρc into T
        # W (B, 3, 3): the constant stoichiometry with −ΔH/ρc as its T column (a cat: a broadcast
        # addcmul of the same took 1.2 ms at B = 16 384)
        stoich = plant.as_tensor(((-1.0, 1.0), (0.0, -1.0), (-1.0, 0.0)), p)  # rates → (C_A, C_B)
        self.W = torch.cat([stoich.expand(p.shape[0], 3, 2), (-self.dh / self.rcp).unsqueeze(-1)], dim=2)
        self._fixed: dict[str, torch.Tensor] = {}

    def _rates(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(f, t_safe, exp(−E/T), k, (C_A, C_B, C_A²), r, x_in − x)`` at ``x``."""
        t_safe = torch.clamp(x[:, 2:3], min=self.t_floor)
        arr = torch.exp(self.neg_e / t_safe)  # (B, 3)
        k = self.k0 * arr
        conc = torch.cat([x[:, 0:2], x[:, 0:1] * x[:, 0:1]], dim=1)
        r = k * conc
        diff = self.feed - x
        base = torch.addcmul(self.heat, self.dil, diff)
        f = baddbmm(base.unsqueeze(1), r.unsqueeze(1), self.W).squeeze(1)
        return f, t_safe, arr, k, conc, r, diff

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return self._rates(x)[0]

    def _const(self, name: str, make) -> torch.Tensor:
        """A term that depends on u and p only, made at its first use and kept for the other stages."""
        t = self._fixed.get(name)
        if t is None:
            t = self._fixed[name] = make()
        return t

    def f_jac(
        self, x: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        f, t_safe, arr, k, conc, r, diff = self._rates(x)
        ca, cb, temp = x[:, 0:1], x[:, 1:2], x[:, 2:3]
        live = (temp >= self.t_floor).to(x.dtype)  # d t_safe / dT (1 where the clamp is inactive)
        inv_t2 = live / (t_safe * t_safe)
        rt = k * self.e * inv_t2 * conc  # ∂r_i/∂T = k_i' conc_i
        zero = torch.zeros_like(ca)
        dr = torch.cat([
            k[:, 0:1], zero, rt[:, 0:1],  # ∂r1/∂(C_A, C_B, T)
            zero, k[:, 1:2], rt[:, 1:2],  # ∂r2/∂x
            2.0 * k[:, 2:3] * ca, zero, rt[:, 2:3],  # ∂r3/∂x
        ], dim=1).view(-1, 3, 3)  # fmt: skip
        eye = self.plant.as_tensor(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), x)
        neg_dil = self._const("neg_dil", lambda: -self.dil.unsqueeze(-1) * eye)  # −F/V I
        w_t = self._const("w_t", lambda: self.W.transpose(1, 2).contiguous())  # a view: copied by each bmm
        fx = baddbmm(neg_dil, w_t, dr)  # Wᵀ ∂r/∂x − F/V I
        if wrt == "x":
            return f, fx, None
        if wrt == "u":
            q_col = self._const("q_col", lambda: torch.cat([zero, zero, 1.0 / self.rcp], dim=1).unsqueeze(-1))
            return f, fx, torch.cat([diff.unsqueeze(-1), q_col], dim=2)
        if wrt == "p":
            p = self.p
            rho, cp, rcp = p[:, 11:12], p[:, 12:13], self.rcp
            x1, x2, x3 = arr[:, 0:1], arr[:, 1:2], arr[:, 2:3]
            r1, r2, r3 = r[:, 0:1], r[:, 1:2], r[:, 2:3]
            ca2 = conc[:, 2:3]
            dh1, dh2, dh3 = self.dh[:, 0:1], self.dh[:, 1:2], self.dh[:, 2:3]
            dil = self.dil
            heat_x = self.u[:, 1:2] - (self.dh * r).sum(1, keepdim=True)  # X = Q − Σ ΔH_i r_i
            inv_t = 1.0 / t_safe

            def col(a, b, c):  # one (B, 3) column per parameter, in the order of ``p``
                return torch.cat([a, b, c], dim=1)

            cols = [
                col(-ca * x1, ca * x1, -dh1 * ca * x1 / rcp),  # k10
                col(zero, -cb * x2, -dh2 * cb * x2 / rcp),  # k20
                col(-ca2 * x3, zero, -dh3 * ca2 * x3 / rcp),  # k30
                col(r1 * inv_t, -r1 * inv_t, dh1 * r1 * inv_t / rcp),  # E1 (∂r1/∂E1 = −r1/T)
                col(zero, r2 * inv_t, dh2 * r2 * inv_t / rcp),  # E2
                col(r3 * inv_t, zero, dh3 * r3 * inv_t / rcp),  # E3
                col(zero, zero, -r1 / rcp),  # dH1
                col(zero, zero, -r2 / rcp),  # dH2
                col(zero, zero, -r3 / rcp),  # dH3
                col(dil, zero, zero),  # C_A0
                col(zero, zero, dil),  # T0
                col(zero, zero, -heat_x / (rcp * rho)),  # rho
                col(zero, zero, -heat_x / (rcp * cp)),  # Cp
            ]
            return f, fx, torch.stack(cols, dim=2)
        raise ValueError(f"wrt must be 'x', 'u' or 'p', got {wrt!r}")
