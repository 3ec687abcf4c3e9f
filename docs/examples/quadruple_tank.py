"""Johansson's quadruple-tank process — a plant added outside the package, with ``f`` and ``g`` only.

This file is the worked example of ``docs/add_a_plant.md``: a :class:`~rknn_torch.plants.Plant`
subclass with its metadata, ``f`` and ``g``; every derivative the controller needs comes from
torch.func (no hand-derived partials). Its scenario data are in ``conf/plant/quadruple_tank.yaml``
beside it. K. H. Johansson, "The quadruple-tank process: a multivariable laboratory process with
an adjustable zero", IEEE Trans. Control Syst. Technol. 8(3), 2000 — the minimum-phase setting P−.

State: the four levels h1…h4 [cm] (tanks 3 and 4 sit above tanks 1 and 2 and drain into them).
Inputs: the pump voltages v1, v2 [V] in [0, 10]. Outputs: y = (h1, h2) [cm]. Time in s.

    dh1/dt = −a1/A1 √(2g h1) + a3/A1 √(2g h3) + γ1 k1/A1 v1
    dh2/dt = −a2/A2 √(2g h2) + a4/A2 √(2g h4) + γ2 k2/A2 v2
    dh3/dt = −a3/A3 √(2g h3) + (1 − γ2) k2/A3 v2
    dh4/dt = −a4/A4 √(2g h4) + (1 − γ1) k1/A4 v1
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rknn_torch.plants import Plant, Signal, register_plant


@dataclass(frozen=True)
class QuadrupleTankParams:
    A1: float = 28.0  # cm², tank cross-sections
    A2: float = 32.0  # cm²
    A3: float = 28.0  # cm²
    A4: float = 32.0  # cm²
    a1: float = 0.071  # cm², outlet holes
    a2: float = 0.057  # cm²
    a3: float = 0.071  # cm²
    a4: float = 0.057  # cm²
    k1: float = 3.33  # cm³/(V s), pump gains
    k2: float = 3.35  # cm³/(V s)
    gamma1: float = 0.7  # –, valve splits (γ1 + γ2 > 1: minimum phase)
    gamma2: float = 0.6  # –
    g: float = 981.0  # cm/s²


@register_plant
class QuadrupleTank(Plant):
    name = "quadruple_tank"
    states = tuple(Signal(f"h{i}", "cm", f"level of tank {i}") for i in range(1, 5))
    inputs = (Signal("v1", "V", "pump 1 voltage"), Signal("v2", "V", "pump 2 voltage"))
    outputs = (Signal("h1", "cm", "level of tank 1"), Signal("h2", "cm", "level of tank 2"))
    params = (
        *(Signal(f"A{i}", "cm²", f"cross-section of tank {i}") for i in range(1, 5)),
        *(Signal(f"a{i}", "cm²", f"outlet of tank {i}") for i in range(1, 5)),
        Signal("k1", "cm³/(V s)", "pump 1 gain"),
        Signal("k2", "cm³/(V s)", "pump 2 gain"),
        Signal("gamma1", "-", "valve 1 split"),
        Signal("gamma2", "-", "valve 2 split"),
        Signal("g", "cm/s²", "gravity"),
    )
    nominal = QuadrupleTankParams()
    estimable = ("gamma1", "gamma2")
    param_bounds = {"gamma1": (0.0, 1.0), "gamma2": (0.0, 1.0)}
    u_min = (0.0, 0.0)
    u_max = (10.0, 10.0)
    x_min = (0.0, 0.0, 0.0, 0.0)
    x_max = (None, None, None, None)
    T_s = 2.0  # s; the slowest open-loop time constant is ≈ 90 s
    time_unit = "s"
    y_offset = (12.4, 12.7)  # cm: Johansson's operating point P−
    y_scale = (1.0, 1.0)  # cm
    # the steady state of (h1, h2) = (12.4, 12.7) cm, solved from f = 0 (docs/add_a_plant.md)
    x0 = (12.4, 12.7, 1.5919485907062887, 1.4550955373467338)
    u0 = (3.0486293287105495, 2.961198844799502)
    output_states = (0, 1)
    operating_range = ((10.0, 15.0), (10.0, 15.0))  # cm, both pumps ≥ 5 % inside their range

    def f(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The four mass balances ``dh/dt (B, 4)`` [cm/s]."""
        A, a = p[:, 0:4], p[:, 4:8]
        k1, k2, g1, g2, grav = (p[:, i : i + 1] for i in range(8, 13))
        # √(2 g h) with h floored just above 0: an empty tank drains nothing, and the slope stays finite
        out = a * torch.sqrt(2.0 * grav * torch.clamp(x, min=1e-6))
        v1, v2 = u[:, 0:1], u[:, 1:2]
        inflow = torch.cat([g1 * k1 * v1, g2 * k2 * v2, (1.0 - g2) * k2 * v2, (1.0 - g1) * k1 * v1], dim=1)
        from_above = torch.cat([out[:, 2:3], out[:, 3:4], torch.zeros_like(out[:, :2])], dim=1)
        return (inflow + from_above - out) / A

    def g(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The measured levels ``(h1, h2)``: ``(B, 2)``."""
        return x[:, 0:2].clone()
