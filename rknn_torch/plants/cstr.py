"""Four-state CSTR of Klatt & Engell, as in do-mpc's ``examples/CSTR/template_model.py``.

Description
    A continuous stirred-tank reactor with a cooling jacket and the Van de Vusse reactions
    A → B → C, 2A → D. The product concentration C_b and the reactor temperature T_R are
    measured and controlled through the feed flow F (a dilution rate) and the heat Q̇ removed
    through the jacket. Two uncertain kinetic factors, α (the activation energy of 2A → D) and
    β (the collision factor of A → B), are do-mpc's robust-MPC parameters (α ∈ {1, 1.05, 0.95},
    β ∈ {1, 1.1, 0.9}).

State (n_x = 4)

    | Num | State | Unit  | Description                 | Bounds |
    |-----|-------|-------|-----------------------------|--------|
    | 0   | C_a   | mol/l | concentration of A          | [0, ∞) |
    | 1   | C_b   | mol/l | concentration of B          | [0, ∞) |
    | 2   | T_R   | °C    | reactor temperature         | –      |
    | 3   | T_K   | °C    | jacket (coolant) temperature| –      |

Inputs (n_u = 2)

    | Num | Input | Unit | Min   | Max |
    |-----|-------|------|-------|-----|
    | 0   | F     | 1/h  | 5     | 100 |
    | 1   | Q_dot | kW   | −8500 | 0   |

Outputs (n_y = 2): y1 = C_b [mol/l], y2 = T_R [°C] (``output_states = (1, 2)``).

Parameters (do-mpc's values; order of ``p``)

    | Num | Name  | Value     | Unit        | Description                              | Estimable | Bounds       |
    |-----|-------|-----------|-------------|------------------------------------------|-----------|--------------|
    | 0   | alpha | 1.0       | –           | factor on E_ad (uncertain)               | yes       | [0.9, 1.1]   |
    | 1   | beta  | 1.0       | –           | factor on k0_ab (uncertain)              | yes       | [0.8, 1.2]   |
    | 2   | k0_ab | 1.287e12  | 1/h         | collision factor, A → B                  | no        |              |
    | 3   | k0_bc | 1.287e12  | 1/h         | collision factor, B → C                  | no        |              |
    | 4   | k0_ad | 9.043e9   | l/(mol·h)   | collision factor, 2A → D                 | no        |              |
    | 5   | E_ab  | 9758.3    | K           | activation energy ÷ R, A → B             | no        |              |
    | 6   | E_bc  | 9758.3    | K           | activation energy ÷ R, B → C             | no        |              |
    | 7   | E_ad  | 8560.0    | K           | activation energy ÷ R, 2A → D            | no        |              |
    | 8   | dH_ab | 4.2       | kJ/mol      | reaction enthalpy, A → B                 | no        |              |
    | 9   | dH_bc | −11.0     | kJ/mol      | reaction enthalpy, B → C                 | no        |              |
    | 10  | dH_ad | −41.85    | kJ/mol      | reaction enthalpy, 2A → D                | no        |              |
    | 11  | rho   | 0.9342    | kg/l        | density                                  | no        |              |
    | 12  | cp    | 3.01      | kJ/(kg·K)   | heat capacity of the reactor contents    | no        |              |
    | 13  | cp_k  | 2.0       | kJ/(kg·K)   | heat capacity of the coolant             | no        |              |
    | 14  | A_R   | 0.215     | m²          | area of the reactor wall                 | no        |              |
    | 15  | V_R   | 10.01     | l           | reactor volume                           | no        |              |
    | 16  | m_k   | 5.0       | kg          | coolant mass                             | no        |              |
    | 17  | T_in  | 130.0     | °C          | feed temperature                         | yes       | [100, 160]   |
    | 18  | K_w   | 4032.0    | kJ/(h·m²·K) | heat-transfer coefficient of the wall    | no        |              |
    | 19  | C_A0  | 5.1       | mol/l       | feed concentration of A                  | yes       | [4.5, 5.7]   |

    Bounds (decisions): α sits in an exponent — at T_R ≈ 138 °C, E_ad/T ≈ 21, so α ± 0.1
    scales K_3 by e^{∓2.1} ≈ 8× (already at α = 0.95 holding the operating point needs
    Q̇ < −8500 kW), hence twice do-mpc's ±5 % and no more. β scales K_1 linearly: ±20 % is twice
    do-mpc's ±10 % and contains the scenario law 1 ± 0.1 with room. C_A0: 4.5–5.7 mol/l, the
    range do-mpc's template names for the feed ((5.7 + 4.5)/2 = 5.1). T_in: ±30 K around 130 °C.
    The collision factors are not estimable: k0_ab is β's twin (not identifiable beside it).

Model (do-mpc's equations, its units kept literally)

    K_1 = β k0_ab exp(−E_ab/(T_R + 273.15)),  K_2 = k0_bc exp(−E_bc/(T_R + 273.15)),
    K_3 = k0_ad exp(−α E_ad/(T_R + 273.15))
    dC_a/dt = F (C_A0 − C_a) − K_1 C_a − K_3 C_a²
    dC_b/dt = −F C_b + K_1 C_a − K_2 C_b
    dT_R/dt = (K_1 C_a ΔH_ab + K_2 C_b ΔH_bc + K_3 C_a² ΔH_ad)/(−ρ c_p) + F (T_in − T_R)
              + K_w A_R (T_K − T_R)/(ρ c_p V_R)
    dT_K/dt = (Q̇ + K_w A_R (T_R − T_K))/(m_k c_p,k)

    Units as do-mpc writes them: time in hours, Q̇ labelled kW but entering dT_K/dt beside
    K_w A_R (T_R − T_K) in kJ/h, i.e. effectively a heat flow in kJ/h (a factor 3600 from
    a true kW). Kept as written so that this plant is do-mpc's example, number for number.

Steady state (default initial state)
    C_b = 0.8 mol/l, T_R = 138 °C → C_a = 1.02924 mol/l, T_K = 135.237 °C, held by
    F = 18.1624 1/h and Q̇ = −2395.07 kW. Solved in closed form at 50 digits (mpmath) and
    rounded: with C_b and T_R fixed the rates K_i are numbers; dC_b/dt = 0 gives
    F = K_1 C_a/C_b − K_2, and putting it into dC_a/dt = 0 leaves the quadratic
    (K_1 + K_3 C_b) C_a² − (K_1 C_A0 + K_2 C_b − K_1 C_b) C_a + K_2 C_b C_A0 = 0, whose smaller
    root (1.0292; the other, 3.59, needs F ≈ 221 1/h) is C_a; dT_R/dt = 0 is then linear in
    T_K and dT_K/dt = 0 gives Q̇ = −K_w A_R (T_R − T_K). The test suite re-solves it with
    ``scipy.optimize.fsolve``. Both inputs are well inside their bounds there: F at 13.9 % of its
    range above 5 1/h, Q̇ at 28 % of its range below 0 (its slack to −8500 is 72 %).

    Why not do-mpc's set-point C_b = 0.6 mol/l: at C_b = 0.6 no T_R puts both inputs ≥ 10 %
    inside (a higher T_R needs more F to keep C_b, but the cooler feed then needs less jacket
    cooling, so F and −Q̇ pull apart; the best is 8.4 % at T_R = 140.75 °C, above do-mpc's soft
    limit T_R ≤ 140 °C). C_b = 0.8, T_R = 138 is the centre of the operating range in C_b, 2 K
    below that limit, and stays ≥ 12 % inside for β ∈ [0.9, 1.1]; 0.6 mol/l is inside the range.

Operating range (``operating_range``)
    C_b ∈ [0.6, 1.0] mol/l × T_R ∈ [136, 141] °C: every set-point of this rectangle has a
    steady state with both inputs at least 5 % of their range inside their bounds. Found
    numerically with the closed form above: for C_b on a 0.05 grid the T_R interval with ≥ 5 %
    margins was scanned (0.05 K steps) — its lower end falls with C_b (135.75 °C at C_b = 0.6,
    F runs out), its upper end is ≈ 141.5–141.9 °C for C_b ∈ [0.6, 1.0] (Q̇ reaches 0) — and the
    rectangle was then checked on a 41 × 56 grid: the smallest margin is 5.15 % (F, at the
    corner C_b = 0.6, T_R = 136 °C). At C_b = 1.15 mol/l no T_R in [125, 145] °C has 5 % margins.

Controller coordinates
    ``y_offset`` = the steady outputs (0.8 mol/l, 138 °C); ``y_scale`` = (0.1 mol/l, 1 K), the
    size of a typical set-point step: the scenario staircase moves C_b by 0.1–0.2 mol/l and T_R
    by 1–2 K, and the whole operating range is 4 × 5 such units (T_R has only a 5 K feasible band).

Time unit: hours, T_s = 0.005 h (do-mpc's ``t_step``).

Stiffness (measured)
    The eigenvalues of ∂f/∂x over the operating range (steady states of a 9 × 11 grid) with F at
    either bound (Q̇ does not enter ∂f/∂x) all have negative real parts, some mildly complex,
    with max |λ| = 221 1/h (F = 100, C_b = 1.0, T_R = 141 °C): |λ|·T_s = 1.10, well inside RK4's
    stability limit (≈ 2.79 on the real axis; max |R(T_s λ)| = 0.97 for RK4's stability
    polynomial R). So one RK4 step of T_s (``model_substeps = 1``) is stable over the whole input
    box and operating range. Over do-mpc's whole state box (C_a, C_b ∈ [0.1, 2] mol/l,
    T_K ∈ [50, 180] °C, F at its bounds) the reaction rates grow with T_R: |λ|·T_s is 2.2 at
    T_R = 160 °C and 2.7 at 165 °C (one step still stable, max |R| = 0.985), but 3.3 at 170 °C and
    5.1 at 180 °C, where one step diverges (|R| up to 15); ``model.substeps=2`` keeps
    max |R| ≤ 0.993 over that whole box. At the steady state the eigenvalues are −15.9, −68.9,
    −89.7, −128.8 1/h; the slowest open-loop time constant over the operating range is 0.115 h
    (C_b = 0.6, T_R = 136 °C; 0.063 h at x0) — the plant is open-loop stable there.

Guard (a decision; do-mpc is silent)
    ``exp(−E/(T_R + 273.15))`` overflows as T_R + 273.15 → 0 or below (a diverging estimate
    can get there). The rates use ``T_abs = max(T_R + 273.15, T_floor)`` with ``T_floor = 200 K``
    (−73 °C), far below any operating point, so every value and gradient stays finite; where the
    clamp is active the rates do not depend on T_R.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from .base import HeldDynamics, Plant, Signal
from .registry import register_plant


@dataclass(frozen=True)
class CSTRParams:
    alpha: float = 1.0  # –, factor on E_ad
    beta: float = 1.0  # –, factor on k0_ab
    k0_ab: float = 1.287e12  # 1/h
    k0_bc: float = 1.287e12  # 1/h
    k0_ad: float = 9.043e9  # l/(mol h)
    E_ab: float = 9758.3  # K
    E_bc: float = 9758.3  # K
    E_ad: float = 8560.0  # K
    dH_ab: float = 4.2  # kJ/mol
    dH_bc: float = -11.0  # kJ/mol
    dH_ad: float = -41.85  # kJ/mol
    rho: float = 0.9342  # kg/l
    cp: float = 3.01  # kJ/(kg K)
    cp_k: float = 2.0  # kJ/(kg K)
    A_R: float = 0.215  # m²
    V_R: float = 10.01  # l
    m_k: float = 5.0  # kg
    T_in: float = 130.0  # °C
    K_w: float = 4032.0  # kJ/(h m² K)
    C_A0: float = 5.1  # mol/l


@register_plant
class CSTR(Plant):
    name = "cstr"
    states = (
        Signal("C_a", "mol/l", "concentration of A"),
        Signal("C_b", "mol/l", "concentration of B"),
        Signal("T_R", "degC", "reactor temperature"),
        Signal("T_K", "degC", "jacket temperature"),
    )
    inputs = (
        Signal("F", "1/h", "feed flow (dilution rate)"),
        Signal("Q_dot", "kW", "heat added to the jacket"),
    )
    outputs = (Signal("C_b", "mol/l", "concentration of B"), Signal("T_R", "degC", "reactor temperature"))
    params = (
        Signal("alpha", "-", "factor on E_ad (uncertain)"),
        Signal("beta", "-", "factor on k0_ab (uncertain)"),
        Signal("k0_ab", "1/h", "collision factor, A -> B"),
        Signal("k0_bc", "1/h", "collision factor, B -> C"),
        Signal("k0_ad", "l/(mol h)", "collision factor, 2A -> D"),
        Signal("E_ab", "K", "activation energy / R, A -> B"),
        Signal("E_bc", "K", "activation energy / R, B -> C"),
        Signal("E_ad", "K", "activation energy / R, 2A -> D"),
        Signal("dH_ab", "kJ/mol", "reaction enthalpy, A -> B"),
        Signal("dH_bc", "kJ/mol", "reaction enthalpy, B -> C"),
        Signal("dH_ad", "kJ/mol", "reaction enthalpy, 2A -> D"),
        Signal("rho", "kg/l", "density"),
        Signal("cp", "kJ/(kg K)", "heat capacity of the reactor contents"),
        Signal("cp_k", "kJ/(kg K)", "heat capacity of the coolant"),
        Signal("A_R", "m²", "area of the reactor wall"),
        Signal("V_R", "l", "reactor volume"),
        Signal("m_k", "kg", "coolant mass"),
        Signal("T_in", "degC", "feed temperature"),
        Signal("K_w", "kJ/(h m² K)", "heat-transfer coefficient of the wall"),
        Signal("C_A0", "mol/l", "feed concentration of A"),
    )
    nominal = CSTRParams()
    estimable = ("alpha", "beta", "T_in", "C_A0")
    param_bounds = {  # see the module docstring
        "alpha": (0.9, 1.1),
        "beta": (0.8, 1.2),
        "T_in": (100.0, 160.0),  # °C
        "C_A0": (4.5, 5.7),  # mol/l
    }
    u_min = (5.0, -8500.0)
    u_max = (100.0, 0.0)
    x_min = (0.0, 0.0, None, None)
    x_max = (None, None, None, None)
    T_s = 0.005
    time_unit = "h"
    # Controller coordinates: C_B in tenths of mol/l, T_R in kelvin, around the operating point.
    y_offset = (0.8, 138.0)
    y_scale = (0.1, 1.0)
    x0 = (1.0292447507293472, 0.8, 138.0, 135.23713299269158)
    u0 = (18.16239500534739, -2395.0741512955265)
    output_states = (1, 2)

    features: ClassVar[tuple[str, ...]] = ("y1", "y2", "de1", "e1", "d2e1", "de2", "e2", "d2e2")
    # Per output (lo, hi), physical: set-points with a steady state ≥ 5 % inside both input bounds.
    operating_range: ClassVar[tuple[tuple[float, float], ...]] = ((0.6, 1.0), (136.0, 141.0))
    model_substeps = 1  # one RK4 step of T_s is stable over the input box and range (docstring)

    T_floor = 200.0  # K (absolute), see the module docstring
    T_zero = 273.15  # K at 0 °C, as do-mpc writes it

    def f(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``d(C_a, C_b, T_R, T_K)/dt (B, 4)`` in mol/(l·h), mol/(l·h), K/h, K/h (the module
        docstring's equations), evaluated in the matrix form of :class:`HeldCSTR` (the tests
        compare it with the equations written out)."""
        return HeldCSTR(self, u, p).f(x)

    def f_jac(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The dynamics with hand-derived partials (see :meth:`Plant.f_jac` and :class:`HeldCSTR`)."""
        return HeldCSTR(self, u, p).f_jac(x, wrt)

    def hold(self, u: torch.Tensor, p: torch.Tensor) -> HeldCSTR:
        """The dynamics with u and p held, their parameter terms computed once (:class:`HeldCSTR`)."""
        return HeldCSTR(self, u, p)

    def g(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Measured ``(C_b, T_R)``: ``(B, 2)``."""
        return x[:, 1:3].clone()  # a copy: writing into y must never touch the state

    def casadi_rhs(self, x, u, p, ca):
        """``dx/dt`` as a CasADi expression: a line-by-line transcription of :meth:`f`.

        ``x, u, p``: CasADi vectors of length 4, 2, 20 (physical units, the plant's order);
        ``ca``: the ``casadi`` module (passed in: this package does not import it).
        """
        c_a, c_b, t_r, t_k = x[0], x[1], x[2], x[3]
        f_in, q_dot = u[0], u[1]
        alpha, beta, k0_ab, k0_bc, k0_ad, e_ab, e_bc, e_ad = (p[i] for i in range(8))
        dh_ab, dh_bc, dh_ad, rho, cp, cp_k, a_r, v_r, m_k, t_in, k_w, c_a0 = (p[i] for i in range(8, 20))
        t_abs = ca.fmax(t_r + self.T_zero, self.T_floor)
        k_1 = beta * k0_ab * ca.exp(-e_ab / t_abs)
        k_2 = k0_bc * ca.exp(-e_bc / t_abs)
        k_3 = k0_ad * ca.exp(-alpha * e_ad / t_abs)
        return ca.vertcat(
            f_in * (c_a0 - c_a) - k_1 * c_a - k_3 * c_a**2,
            -f_in * c_b + k_1 * c_a - k_2 * c_b,
            (k_1 * c_a * dh_ab + k_2 * c_b * dh_bc + k_3 * c_a**2 * dh_ad) / (-rho * cp)
            + f_in * (t_in - t_r)
            + k_w * a_r * (t_k - t_r) / (rho * cp * v_r),
            (q_dot + k_w * a_r * (t_r - t_k)) / (m_k * cp_k),
        )


class HeldCSTR(HeldDynamics):
    """The CSTR with the inputs and the parameters held (see :class:`HeldDynamics`).

    With the rates r = (K_1 C_a, K_2 C_b, K_3 C_a²), K_i = k_i exp(−E_i'/T_abs) where k =
    (β k0_ab, k0_bc, k0_ad), E' = (E_ab, E_bc, α E_ad) and T_abs = max(T_R + 273.15, T_floor),
    the feed x_in = (C_A0, 0, T_in, ·), ρc = ρ c_p, a = K_w A_R/(ρc V_R), b = K_w A_R/(m_k c_p,k),
    the model is

        f = F m ⊙ (x_in − x) + (0, 0, a, −b) (T_K − T_R) + (0, 0, 0, Q̇/(m_k c_p,k)) + Wᵀ r,

        W = [[−1,  1, −ΔH_ab/ρc, 0],
             [ 0, −1, −ΔH_bc/ρc, 0],
             [−1,  0, −ΔH_ad/ρc, 0]]

    (m = (1, 1, 1, 0): the jacket has no feed; row i of W: where rate i goes). The constructor
    computes what depends on u and p only — W, k, −E', x_in, the exchange and heat columns — and
    every stage evaluates the rates and

        ∂f/∂x = Wᵀ ∂r/∂x + A,   A = −F diag(m) + [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, −a, a], [0, 0, b, −b]]
        ∂r/∂x = [[K_1, 0, K_1' C_a, 0], [0, K_2, K_2' C_b, 0], [2 K_3 C_a, 0, K_3' C_a², 0]]
        ∂f/∂(F, Q̇) = [m ⊙ (x_in − x) | (0, 0, 0, 1/(m_k c_p,k))]

    with K_i' = ∂K_i/∂T_R = K_i E_i'/T_abs² (0 where the T_floor clamp is active, as autograd of
    f gives), and ∂f/∂p column by column (:meth:`f_jac`). ``f`` and ``f_jac`` share one op
    sequence for f (bit-identical values: the LM's gain ratio compares F from both).
    """

    def __init__(self, plant: CSTR, u: torch.Tensor, p: torch.Tensor) -> None:
        super().__init__(plant, u, p)
        self.t_floor, self.t_zero = plant.T_floor, plant.T_zero
        zero = torch.zeros_like(p[:, 0:1])
        alpha, beta = p[:, 0:1], p[:, 1:2]
        self.k0 = torch.cat([beta * p[:, 2:3], p[:, 3:5]], dim=1)  # (β k0_ab, k0_bc, k0_ad)
        self.e = torch.cat([p[:, 5:7], alpha * p[:, 7:8]], dim=1)  # (E_ab, E_bc, α E_ad)
        self.neg_e = -self.e
        self.dh = p[:, 8:11]
        self.rcp = p[:, 11:12] * p[:, 12:13]  # ρ c_p
        self.mck = p[:, 16:17] * p[:, 13:14]  # m_k c_p,k
        self.kwa = p[:, 18:19] * p[:, 14:15]  # K_w A_R
        self.a_ex = self.kwa / (self.rcp * p[:, 15:16])  # K_w A_R/(ρ c_p V_R)
        self.b_ex = self.kwa / self.mck  # K_w A_R/(m_k c_p,k)
        self.dil = u[:, 0:1]
        self.feed = torch.cat([p[:, 19:20], zero, p[:, 17:18], zero], dim=1)  # x_in (0 for T_K)
        self.heat = torch.cat([zero, zero, zero, u[:, 1:2] / self.mck], dim=1)  # Q̇/(m_k c_p,k) into T_K
        self.ex = torch.cat([zero, zero, self.a_ex, -self.b_ex], dim=1)  # times (T_K − T_R)
        self.neg_mask = plant.as_tensor((-1.0, -1.0, -1.0, 0.0), p)  # x ↦ −m ⊙ x
        stoich = plant.as_tensor(((-1.0, 1.0), (0.0, -1.0), (-1.0, 0.0)), p)  # rates → (C_a, C_b)
        self.W = torch.cat(
            [
                stoich.expand(p.shape[0], 3, 2),
                (-self.dh / self.rcp).unsqueeze(-1),
                zero.expand(-1, 3).unsqueeze(-1),
            ],
            dim=2,
        )  # (B, 3, 4)
        self._fixed: dict[str, torch.Tensor] = {}

    def _rates(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(f, t_raw, t_abs, exp(−E'/T_abs), K, (C_a, C_b, C_a²), r, m ⊙ (x_in − x), T_K − T_R)``."""
        t_raw = x[:, 2:3] + self.t_zero
        t_abs = torch.clamp(t_raw, min=self.t_floor)
        arr = torch.exp(self.neg_e / t_abs)  # (B, 3)
        k = self.k0 * arr
        conc = torch.cat([x[:, 0:2], x[:, 0:1] * x[:, 0:1]], dim=1)
        r = k * conc
        diff = torch.addcmul(self.feed, x, self.neg_mask)  # (C_A0 − C_a, −C_b, T_in − T_R, 0)
        d_t = x[:, 3:4] - x[:, 2:3]  # T_K − T_R
        base = torch.addcmul(torch.addcmul(self.heat, self.dil, diff), self.ex, d_t)
        f = torch.baddbmm(base.unsqueeze(1), r.unsqueeze(1), self.W).squeeze(1)
        return f, t_raw, t_abs, arr, k, conc, r, diff, d_t

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return self._rates(x)[0]

    def _const(self, name: str, make) -> torch.Tensor:
        """A term that depends on u and p only, made at its first use and kept for the other stages."""
        t = self._fixed.get(name)
        if t is None:
            t = self._fixed[name] = make()
        return t

    def _lin_x(self) -> torch.Tensor:
        """``A (B, 4, 4)``: the part of ∂f/∂x that does not depend on x (dilution and wall exchange)."""
        z = torch.zeros_like(self.dil)
        nd, a, b = -self.dil, self.a_ex, self.b_ex
        return torch.cat([
            nd, z, z, z,
            z, nd, z, z,
            z, z, nd - a, a,
            z, z, b, -b,
        ], dim=1).view(-1, 4, 4)  # fmt: skip

    def f_jac(
        self, x: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        f, t_raw, t_abs, arr, k, conc, r, diff, d_t = self._rates(x)
        ca, cb = x[:, 0:1], x[:, 1:2]
        live = (t_raw >= self.t_floor).to(x.dtype)  # d T_abs / d T_R (1 where the clamp is inactive)
        inv_t = 1.0 / t_abs
        inv_t2 = live * inv_t * inv_t
        rt = k * self.e * inv_t2 * conc  # ∂r_i/∂T_R = K_i' conc_i
        zero = torch.zeros_like(ca)
        dr = torch.cat([
            k[:, 0:1], zero, rt[:, 0:1], zero,  # ∂r1/∂(C_a, C_b, T_R, T_K)
            zero, k[:, 1:2], rt[:, 1:2], zero,  # ∂r2/∂x
            2.0 * k[:, 2:3] * ca, zero, rt[:, 2:3], zero,  # ∂r3/∂x
        ], dim=1).view(-1, 3, 4)  # fmt: skip
        lin = self._const("lin_x", self._lin_x)
        w_t = self._const("w_t", lambda: self.W.transpose(1, 2).contiguous())
        fx = torch.baddbmm(lin, w_t, dr)  # Wᵀ ∂r/∂x + A
        if wrt == "x":
            return f, fx, None
        if wrt == "u":
            q_col = self._const(
                "q_col", lambda: torch.cat([zero, zero, zero, 1.0 / self.mck], dim=1).unsqueeze(-1)
            )
            return f, fx, torch.cat([diff.unsqueeze(-1), q_col], dim=2)
        if wrt == "p":
            p = self.p
            rho, cp, cp_k, a_r, v_r, m_k, k_w = (p[:, i : i + 1] for i in (11, 12, 13, 14, 15, 16, 18))
            rcp = self.rcp
            x1, x2, x3 = arr[:, 0:1], arr[:, 1:2], arr[:, 2:3]
            r1, r2, r3 = r[:, 0:1], r[:, 1:2], r[:, 2:3]
            ca2 = conc[:, 2:3]
            dh1, dh2, dh3 = self.dh[:, 0:1], self.dh[:, 1:2], self.dh[:, 2:3]
            alpha, beta, e_ad = p[:, 0:1], p[:, 1:2], p[:, 7:8]
            dil = self.dil
            # the heat terms of dT_R/dt without the feed: H = −Σ ΔH_i r_i/ρc + a (T_K − T_R)
            heat_r = torch.addcmul(-(self.dh * r).sum(1, keepdim=True) / rcp, self.a_ex, d_t)
            f_k = f[:, 3:4]

            def col(a, b, c, d):  # one (B, 4) column per parameter, in the order of ``p``
                return torch.cat([a, b, c, d], dim=1)

            def rate_col(d1, d2, d3):  # Wᵀ δr for a change δr = (d1, d2, d3) of the rates
                return col(-d1 - d3, d1 - d2, -(dh1 * d1 + dh2 * d2 + dh3 * d3) / rcp, zero)

            dr1_k0 = ca * x1  # ∂r1/∂(β k0_ab)
            cols = [
                rate_col(zero, zero, -r3 * e_ad * inv_t),  # alpha (∂r3/∂α = −r3 E_ad/T)
                rate_col(p[:, 2:3] * dr1_k0, zero, zero),  # beta
                rate_col(beta * dr1_k0, zero, zero),  # k0_ab
                rate_col(zero, cb * x2, zero),  # k0_bc
                rate_col(zero, zero, ca2 * x3),  # k0_ad
                rate_col(-r1 * inv_t, zero, zero),  # E_ab (∂r1/∂E_ab = −r1/T)
                rate_col(zero, -r2 * inv_t, zero),  # E_bc
                rate_col(zero, zero, -alpha * r3 * inv_t),  # E_ad
                col(zero, zero, -r1 / rcp, zero),  # dH_ab
                col(zero, zero, -r2 / rcp, zero),  # dH_bc
                col(zero, zero, -r3 / rcp, zero),  # dH_ad
                col(zero, zero, -heat_r / rho, zero),  # rho
                col(zero, zero, -heat_r / cp, zero),  # cp
                col(zero, zero, zero, -f_k / cp_k),  # cp_k
                col(zero, zero, k_w * d_t / (rcp * v_r), -k_w * d_t / self.mck),  # A_R
                col(zero, zero, -self.a_ex * d_t / v_r, zero),  # V_R
                col(zero, zero, zero, -f_k / m_k),  # m_k
                col(zero, zero, dil, zero),  # T_in
                col(zero, zero, a_r * d_t / (rcp * v_r), -a_r * d_t / self.mck),  # K_w
                col(dil, zero, zero, zero),  # C_A0
            ]
            return f, fx, torch.stack(cols, dim=2)
        raise ValueError(f"wrt must be 'x', 'u' or 'p', got {wrt!r}")
