"""A frozen, offset-free prior law added to the RK-NN's step (a warm start that keeps the cold start).

    u⁻[n] = f_NN(Θ, C[n]) + Δ_p[n],   Δ_p[n] = f_P(Θ_p, C_p[n]) − u[n−1]

f_NN is the paper's network (eqs. 62–63) with the online weights Θ, which start cold (W = 0) and
are adapted by the LM every step exactly as without a prior; f_P is a second RK-NN with its own
features C_p and frozen weights Θ_p (a pretraining's fit), *offset-free*
(:class:`~rknn_torch.control.network.RKNNNetwork` with ``rest_map``): every slope is taken
relative to the features at rest at the reference, so Δ_p = 0 wherever the loop is at rest,
whatever Θ_p is. Δ_p does not depend on Θ, so G = ∂u⁻/∂Θ, the LM step and δu are the paper's, at
u⁻ shifted by Δ_p (:class:`Shifted`).

Not in the paper; why (docs/pretraining.md, "A prior that holds at rest"): a network fitted to
the nominal model's K-step optimum learns the optimum's pull toward the nominal steady input at
rest (rest gain −1), which a plant off its model does not share, and δu then fights it on every
step. A *whole* network made offset-free does not learn that pull either, but its Jacobian
∂u/∂Θ vanishes at rest while the K-step residual there does not, so the online LM's steps grow
as the loop settles and drive its weights far (tried: from W = 0, in the CSTR's and the three
tanks' validation loops, single environments ended orders of magnitude worse than the cold
start). Here the online network is the cold start itself; with Θ_p's output weights 0 the law is
the cold start bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from .._checks import check_shape
from .features import FeatureSpec
from .network import RKNNNetwork


@dataclass
class PriorLaw:
    """The frozen law f_P: its features, its offset-free network and weights ``theta (B, Z_p)``."""

    features: FeatureSpec
    network: RKNNNetwork
    theta: torch.Tensor

    def __post_init__(self) -> None:
        if not self.network.offset_free:
            raise ValueError("a prior law must be offset-free (RKNNNetwork(..., rest_map=...))")
        check_shape("prior theta", self.theta, ("B", self.network.Z))

    @classmethod
    def build(
        cls,
        plant,
        features: tuple[str, ...],
        neurons: int,
        theta: torch.Tensor,
        T_c: float = 1.0,
    ) -> PriorLaw:
        """The prior of ``neurons`` S and ``features`` (Ω names) for ``plant``, weights ``theta``
        ``(B, Z_p)`` (their dtype and device)."""
        spec = FeatureSpec(tuple(features), plant.n_y, plant.n_u, tuple(plant.param_names))
        rest = spec.rest_map().to(theta)
        return cls(spec, RKNNNetwork(plant.n_u, spec.n_features, neurons, T_c, rest_map=rest), theta)

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, plant, batch: int, dtype: torch.dtype, device: torch.device | str
    ) -> PriorLaw:
        """The prior of a checkpoint saved with ``prior=True`` (:func:`~rknn_torch.checkpoint.
        save_controller`), its Θ_p broadcast to ``batch`` environments."""
        from ..checkpoint import load_controller, read_controller

        ck = read_controller(path, "controller.prior")
        ck = load_controller(path, plant.name, tuple(ck["features"]), int(ck["neurons"]), batch, prior=True)
        theta = ck["theta"].to(dtype=dtype, device=device)
        return cls.build(plant, tuple(ck["features"]), int(ck["neurons"]), theta, float(ck["T_c"]))

    def to(self, batch: int, dtype: torch.dtype, device: torch.device | str) -> PriorLaw:
        """The same law for a controller of ``batch`` environments on ``dtype``/``device``: Θ_p
        ``(1, Z_p)`` broadcast (or ``(batch, Z_p)`` kept), the rest map moved with it."""
        theta = self.theta.to(dtype=dtype, device=device)
        if theta.shape[0] == 1 and batch > 1:
            theta = theta.expand(batch, -1)
        check_shape("prior theta", theta, (batch, self.network.Z))
        net = self.network
        rest = net.rest_map.to(dtype=dtype, device=device)
        moved = RKNNNetwork(net.layout.R, net.layout.N, net.layout.S, net.T_c, net.tableau, rest_map=rest)
        return PriorLaw(self.features, moved, theta)

    def check_horizon(self, horizon: int) -> None:
        """``ValueError`` when the prior's preview errors read beyond the run's horizon K."""
        k = self.features.preview_steps
        if k > horizon:
            raise ValueError(
                f"the prior's features {list(self.features.names)} preview {k} steps, beyond "
                f"controller.horizon = {horizon} (a prior is pretrained with its horizon: set it to ≥ {k})"
            )

    def step(
        self,
        u_prev: torch.Tensor,
        y: torch.Tensor,
        r: torch.Tensor,
        e_hist: torch.Tensor,
        r_ahead: torch.Tensor | None,
        p_rel: torch.Tensor | None,
    ) -> torch.Tensor:
        """Δ_p ``(B, R)`` = f_P(Θ_p, C_p) − u[n−1], C_p built from the loop's signals as
        :meth:`FeatureSpec.build <rknn_torch.control.features.FeatureSpec.build>` takes them."""
        c = self.features.build(u_prev, y, r, e_hist, r_ahead, p_rel)
        return self.network.control(self.theta, c) - u_prev


class Shifted:
    """``network`` with a fixed offset on its output, ``control(Θ, C) + offset`` (B, R): what the
    LM sees when a prior's Δ_p is added to the online network's step (∂/∂Θ unchanged)."""

    def __init__(self, network: RKNNNetwork, offset: torch.Tensor) -> None:
        self.network, self.offset = network, offset

    def __getattr__(self, name: str):
        return getattr(self.network, name)

    def control(self, theta: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return self.network.control(theta, c) + self.offset

    def control_jacobian(
        self, theta: torch.Tensor, c: torch.Tensor, method: str = "analytic"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        u, g = self.network.control_jacobian(theta, c, method)
        return u + self.offset, g
