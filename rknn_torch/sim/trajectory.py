"""What a simulation records, batch first (physical units unless noted)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch

RECORDED = (
    "y",
    "y_meas",
    "r",
    "u",
    "u_nn",
    "du",
    "theta_hat",
    "theta_true",
    "F",
    "mu",
    "theta",
    "x",
    "x_hat",
)
"""The per-step fields of a :class:`Trajectory`, each ``(B, T, …)``."""


@dataclass
class Trajectory:
    """A recorded run.

    t (T,); y (B,T,Q) true outputs; y_meas (B,T,Q) readings; r (B,T,Q); u (B,T,R) applied input;
    u_nn (B,T,R) the controller's own output (RK-NN: u⁺); du (B,T,R) its correction (δu);
    theta_hat (B,T,n_θ) and theta_true (B,T,n_θ) for the estimated parameters; F (B,T) objective;
    mu (B,T) LM damping; theta (B,T,Z) weights after the step (Z = 0 without weights);
    x (B,T,n_x) true states; x_hat (B,T,n_x) estimates (NaN without an observer);
    times_ms {op: (T,)}; counters {name: (B,)}; estimated: the names of θ̂'s columns.
    """

    t: torch.Tensor
    y: torch.Tensor
    y_meas: torch.Tensor
    r: torch.Tensor
    u: torch.Tensor
    u_nn: torch.Tensor
    du: torch.Tensor
    theta_hat: torch.Tensor
    theta_true: torch.Tensor
    F: torch.Tensor
    mu: torch.Tensor
    theta: torch.Tensor
    x: torch.Tensor
    x_hat: torch.Tensor
    times_ms: dict[str, torch.Tensor]
    counters: dict[str, torch.Tensor] = field(default_factory=dict)
    estimated: tuple[str, ...] = ()

    @property
    def batch(self) -> int:
        return self.y.shape[0]


def slice_trajectory(traj: Trajectory, i: int, j: int | None = None) -> Trajectory:
    """Environment ``i`` of a batched trajectory, as a B = 1 trajectory — or environments
    ``[i, j)`` when ``j`` is given. A negative ``i`` counts from the end, as in Python; an ``i``
    outside the batch raises :class:`IndexError` (a plain slice would give B = 0 silently)."""
    if j is None:
        B = traj.batch
        if not -B <= i < B:
            raise IndexError(f"slice_trajectory: environment {i} of a batch of {B}")
        i = i % B
        j = i + 1
    out = {}
    for f in fields(Trajectory):
        v = getattr(traj, f.name)
        if f.name in ("t", "times_ms", "estimated"):
            out[f.name] = v
        elif f.name == "counters":
            out[f.name] = {k: c[i:j] for k, c in v.items()}
        else:
            out[f.name] = v[i:j]
    return Trajectory(**out)
