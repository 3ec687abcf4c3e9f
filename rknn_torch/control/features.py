"""The controller's input features ``C[n] = [u[n−1]; Ω[n]]`` (paper eq. 61, section 5).

Features are configuration, not code. A feature list names the entries of Ω[n], each for one
output q (1-based, as in the paper):

    ``y{q}``   y_q[n]                                  measured/filtered output
    ``r{q}``   r_q[n]                                  reference
    ``e{q}``   e_q[n] = r_q[n] − y_q[n]                tracking error
    ``de{q}``  e_q[n] − e_q[n−1]                       its first difference
    ``d2e{q}`` e_q[n] − 2 e_q[n−1] + e_q[n−2]          its second difference
    ``pe{q}_{k}`` r_q[n+k] − y_q[n], 1 ≤ k ≤ K          the error previewed k steps ahead

The paper's lists (section 5), held by each plant class (``Plant.features``):

    three tanks (10 features):  u1 u2 | y1 y2 de1 e1 d2e1 de2 e2 d2e2
    Van de Vusse (8 features):  u1 u2 | y1 y2 de1 d2e1 de2 d2e2

A plant without a list gets the three-tank pattern for each of its outputs
(:meth:`Plant.controller_features <rknn_torch.plants.base.Plant.controller_features>`).

u[n−1] always comes first (the RK-NN integrates it, eq. 62–63) and is not listed. Every
feature is in the controller's scaled coordinates (see ``Plant.scale_y``/``scale_u``).

``pe{q}_{k}`` is not in the paper. Its K-step objective scores the control against the
references r[n+1..n+K] (``controller.preview``), but the paper's features see r[n] only: a
network of them cannot know that a set-point change is coming, so δu has to make every move
the objective starts ahead of a change. Measured on the pretraining's random staircases (CSTR,
S = 8, held-out environments): the pooled fit with the K preview errors of each output closes
92 % of the gap between holding u and the K-step optimum, without them 45 %
(``scripts/feature_gap.py``, docs/pretraining.md). Without ``controller.preview`` the horizon's
references are r[n], and ``pe{q}_{k}`` = e_q[n].

Decision: y[n] in Ω is the EKF's filtered output g(x̃[n]) by default (``source="filtered"``);
the paper writes y[n] but its noise cases (σ = 0.05 m on 0.15 m levels) would feed the network
raw noise. ``source="measured"`` gives the paper's literal choice.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch

_PATTERN = re.compile(r"^(y|r|e|de|d2e)([1-9][0-9]*)$")
_PREVIEW = re.compile(r"^pe([1-9][0-9]*)_([1-9][0-9]*)$")


def _parse(name: str) -> tuple[str, int, int]:
    """``(kind, q, k)`` of a feature name (q 1-based; k the preview step, 0 for the others)."""
    m = _PATTERN.match(name)
    if m is not None:
        return m.group(1), int(m.group(2)), 0
    m = _PREVIEW.match(name)
    if m is not None:
        return "pe", int(m.group(1)), int(m.group(2))
    raise ValueError(f"feature {name!r} is not one of y<q>, r<q>, e<q>, de<q>, d2e<q>, pe<q>_<k>")


def preview_features(n_y: int, horizon: int) -> tuple[str, ...]:
    """``pe{q}_{k}`` for every output q and k = 1..``horizon``, output by output."""
    return tuple(f"pe{q}_{k}" for q in range(1, n_y + 1) for k in range(1, horizon + 1))


@dataclass(frozen=True)
class FeatureSpec:
    """A parsed feature list for a plant with ``n_y`` outputs and ``n_u`` inputs."""

    names: tuple[str, ...]
    n_y: int
    n_u: int

    def __post_init__(self) -> None:
        parsed = []
        for name in self.names:
            try:
                kind, q, k = _parse(name)
            except ValueError as err:
                raise ValueError(f"{err} (q = 1..{self.n_y})") from None
            parsed.append((kind, q, k))
            if q > self.n_y:
                raise ValueError(f"feature {name!r} refers to output {q}, but the plant has {self.n_y}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"feature list has duplicates: {list(self.names)}")
        # parsed once: build() runs every step, and inside a compiled step (no regex, no generator)
        object.__setattr__(self, "_parsed", tuple(parsed))
        object.__setattr__(self, "_preview_steps", max([k for _, _, k in parsed], default=0))

    @property
    def n_features(self) -> int:
        """N = R + len(Ω): the length of C[n]."""
        return self.n_u + len(self.names)

    @property
    def preview_steps(self) -> int:
        """The largest k of the ``pe{q}_{k}`` features (0 without any): the references ahead that
        :meth:`build` needs."""
        return self._preview_steps

    def build(
        self,
        u_prev: torch.Tensor,
        y: torch.Tensor,
        r: torch.Tensor,
        e_hist: torch.Tensor,
        r_ahead: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Assemble ``C[n] (B, N)``.

        Args:
            u_prev: u[n−1] scaled, ``(B, n_u)``.
            y: y[n] scaled, ``(B, n_y)``.
            r: r[n] scaled, ``(B, n_y)``.
            e_hist: ``(B, 3, n_y)``: e[n], e[n−1], e[n−2] (scaled).
            r_ahead: r[n+1..n+K] scaled, ``(B, K, n_y)`` with K ≥ :attr:`preview_steps` (needed
                only by ``pe{q}_{k}`` features).
        """
        k_max = self.preview_steps
        if k_max and (r_ahead is None or r_ahead.shape[1] < k_max):
            have = 0 if r_ahead is None else r_ahead.shape[1]
            raise ValueError(
                f"features {list(self.names)} preview {k_max} steps; given the references of {have}"
            )
        e0, e1, e2 = e_hist[:, 0], e_hist[:, 1], e_hist[:, 2]
        table = {
            "y": y,
            "r": r,
            "e": e0,
            "de": e0 - e1,
            "d2e": e0 - 2.0 * e1 + e2,
        }
        cols = [u_prev]
        for kind, q, k in self._parsed:
            if kind == "pe":
                cols.append(r_ahead[:, k - 1, q - 1 : q] - y[:, q - 1 : q])
            else:
                cols.append(table[kind][:, q - 1 : q])
        return torch.cat(cols, dim=1)
