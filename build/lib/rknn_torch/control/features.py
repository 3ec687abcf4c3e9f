"""The controller's input features ``C[n] = [u[n−1]; Ω[n]]`` (paper eq. 61, section 5).

Features are configuration, not code. A feature list names the entries of Ω[n], each for one
output q (1-based, as in the paper):

    ``y{q}``   y_q[n]                                  measured/filtered output
    ``r{q}``   r_q[n]                                  reference
    ``e{q}``   e_q[n] = r_q[n] − y_q[n]                tracking error
    ``de{q}``  e_q[n] − e_q[n−1]                       its first difference
    ``d2e{q}`` e_q[n] − 2 e_q[n−1] + e_q[n−2]          its second difference

The paper's lists (section 5), held by each plant class (``Plant.features``):

    three tanks (10 features):  u1 u2 | y1 y2 de1 e1 d2e1 de2 e2 d2e2
    Van de Vusse (8 features):  u1 u2 | y1 y2 de1 d2e1 de2 d2e2

A plant without a list gets the three-tank pattern for each of its outputs
(:meth:`Plant.controller_features <rknn_torch.plants.base.Plant.controller_features>`).

u[n−1] always comes first (the RK-NN integrates it, eq. 62–63) and is not listed. Every
feature is in the controller's scaled coordinates (see ``Plant.scale_y``/``scale_u``).

Decision: y[n] in Ω is the EKF's filtered output g(x̃[n]) by default (``source="filtered"``);
the paper writes y[n] but its noise cases (σ = 0.05 m on 0.15 m levels) would feed the network
raw noise. ``source="measured"`` gives the paper's literal choice.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch

_PATTERN = re.compile(r"^(y|r|e|de|d2e)([1-9][0-9]*)$")


@dataclass(frozen=True)
class FeatureSpec:
    """A parsed feature list for a plant with ``n_y`` outputs and ``n_u`` inputs."""

    names: tuple[str, ...]
    n_y: int
    n_u: int

    def __post_init__(self) -> None:
        for name in self.names:
            m = _PATTERN.match(name)
            if m is None:
                raise ValueError(
                    f"feature {name!r} is not one of y<q>, r<q>, e<q>, de<q>, d2e<q> (q = 1..{self.n_y})"
                )
            q = int(m.group(2))
            if q > self.n_y:
                raise ValueError(f"feature {name!r} refers to output {q}, but the plant has {self.n_y}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"feature list has duplicates: {list(self.names)}")

    @property
    def n_features(self) -> int:
        """N = R + len(Ω): the length of C[n]."""
        return self.n_u + len(self.names)

    def build(
        self,
        u_prev: torch.Tensor,
        y: torch.Tensor,
        r: torch.Tensor,
        e_hist: torch.Tensor,
    ) -> torch.Tensor:
        """Assemble ``C[n] (B, N)``.

        Args:
            u_prev: u[n−1] scaled, ``(B, n_u)``.
            y: y[n] scaled, ``(B, n_y)``.
            r: r[n] scaled, ``(B, n_y)``.
            e_hist: ``(B, 3, n_y)``: e[n], e[n−1], e[n−2] (scaled).
        """
        e0, e1, e2 = e_hist[:, 0], e_hist[:, 1], e_hist[:, 2]
        table = {
            "y": y,
            "r": r,
            "e": e0,
            "de": e0 - e1,
            "d2e": e0 - 2.0 * e1 + e2,
        }
        cols = [u_prev]
        for name in self.names:
            m = _PATTERN.match(name)
            assert m is not None
            q = int(m.group(2)) - 1
            cols.append(table[m.group(1)][:, q : q + 1])
        return torch.cat(cols, dim=1)
