"""The controller's input features ``C[n] = [u[n−1]; Ω[n]]`` (paper eq. 61, section 5).

Features are configuration, not code. A feature list names the entries of Ω[n], each for one
output q (1-based, as in the paper):

    ``y{q}``   y_q[n]                                  measured/filtered output
    ``r{q}``   r_q[n]                                  reference
    ``e{q}``   e_q[n] = r_q[n] − y_q[n]                tracking error
    ``de{q}``  e_q[n] − e_q[n−1]                       its first difference
    ``d2e{q}`` e_q[n] − 2 e_q[n−1] + e_q[n−2]          its second difference
    ``pe{q}_{k}`` r_q[n+k] − y_q[n], 1 ≤ k ≤ K          the error previewed k steps ahead
    ``th_{name}`` (θ̂_name[n] − θ_nom)/|θ_nom|            the model's parameter estimate, relative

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

``th_{name}`` is not in the paper either: the network's view of the model's parameter estimate
θ̂ (the observer's; with the estimator off, the nominal or prior value), relative so that it is
dimensionless and 0 at the nominal model — (θ̂ − θ_nom)/|θ_nom|, θ̂ itself where θ_nom = 0
(:func:`relative_params`). A network pretrained across a parameter range
(``pretrain.collect_param_shift``) needs it to tell the draws apart, since the steady input for a
reference depends on θ (docs/pretraining.md).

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
_PARAM = re.compile(r"^th_([A-Za-z_][A-Za-z0-9_]*)$")


def _parse(name: str, params: tuple[str, ...] = ()) -> tuple[str, int, int]:
    """``(kind, q, k)`` of a feature name (q 1-based; k the preview step, 0 for the others; for
    ``th_<name>`` q is the parameter's 0-based index in ``params``)."""
    m = _PARAM.match(name)
    if m is not None:
        if not params:
            raise ValueError(
                f"feature {name!r} reads a parameter estimate, but no parameter names were given "
                "(FeatureSpec(..., params=plant.param_names))"
            )
        if m.group(1) not in params:
            raise ValueError(
                f"feature {name!r}: {m.group(1)!r} is not a parameter of the plant: {list(params)}"
            )
        return "th", params.index(m.group(1)), 0
    m = _PATTERN.match(name)
    if m is not None:
        return m.group(1), int(m.group(2)), 0
    m = _PREVIEW.match(name)
    if m is not None:
        return "pe", int(m.group(1)), int(m.group(2))
    raise ValueError(
        f"feature {name!r} is not one of y<q>, r<q>, e<q>, de<q>, d2e<q>, pe<q>_<k>, th_<parameter>"
    )


def preview_features(n_y: int, horizon: int) -> tuple[str, ...]:
    """``pe{q}_{k}`` for every output q and k = 1..``horizon``, output by output."""
    return tuple(f"pe{q}_{k}" for q in range(1, n_y + 1) for k in range(1, horizon + 1))


@dataclass(frozen=True)
class FeatureSpec:
    """A parsed feature list for a plant with ``n_y`` outputs and ``n_u`` inputs."""

    names: tuple[str, ...]
    n_y: int
    n_u: int
    params: tuple[str, ...] = ()  # the plant's parameter names (``th_<name>`` features)

    def __post_init__(self) -> None:
        parsed = []
        for name in self.names:
            try:
                kind, q, k = _parse(name, tuple(self.params))
            except ValueError as err:
                if name.startswith("th_"):
                    raise
                raise ValueError(f"{err} (q = 1..{self.n_y})") from None
            parsed.append((kind, q, k))
            if kind != "th" and q > self.n_y:
                raise ValueError(f"feature {name!r} refers to output {q}, but the plant has {self.n_y}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"feature list has duplicates: {list(self.names)}")
        # parsed once: build() runs every step, and inside a compiled step (no regex, no generator)
        object.__setattr__(self, "_parsed", tuple(parsed))
        object.__setattr__(self, "_preview_steps", max([k for _, _, k in parsed], default=0))
        object.__setattr__(self, "_reads_params", any(kind == "th" for kind, _, _ in parsed))

    @property
    def n_features(self) -> int:
        """N = R + len(Ω): the length of C[n]."""
        return self.n_u + len(self.names)

    @property
    def preview_steps(self) -> int:
        """The largest k of the ``pe{q}_{k}`` features (0 without any): the references ahead that
        :meth:`build` needs."""
        return self._preview_steps

    @property
    def reads_params(self) -> bool:
        """Whether a ``th_<name>`` feature needs the parameter estimate in :meth:`build`."""
        return self._reads_params

    def build(
        self,
        u_prev: torch.Tensor,
        y: torch.Tensor,
        r: torch.Tensor,
        e_hist: torch.Tensor,
        r_ahead: torch.Tensor | None = None,
        p_rel: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Assemble ``C[n] (B, N)``.

        Args:
            u_prev: u[n−1] scaled, ``(B, n_u)``.
            y: y[n] scaled, ``(B, n_y)``.
            r: r[n] scaled, ``(B, n_y)``.
            e_hist: ``(B, 3, n_y)``: e[n], e[n−1], e[n−2] (scaled).
            r_ahead: r[n+1..n+K] scaled, ``(B, K, n_y)`` with K ≥ :attr:`preview_steps` (needed
                only by ``pe{q}_{k}`` features).
            p_rel: (θ̂[n] − θ_nom)/|θ_nom| (:func:`relative_params`), ``(B, n_p)`` in the order of :attr:`params` (needed only
                by ``th_<name>`` features).
        """
        k_max = self.preview_steps
        if k_max and (r_ahead is None or r_ahead.shape[1] < k_max):
            have = 0 if r_ahead is None else r_ahead.shape[1]
            raise ValueError(
                f"features {list(self.names)} preview {k_max} steps; given the references of {have}"
            )
        if self._reads_params and p_rel is None:
            raise ValueError(f"features {list(self.names)} read the parameter estimate; given none")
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
            elif kind == "th":
                cols.append(p_rel[:, q : q + 1])
            else:
                cols.append(table[kind][:, q - 1 : q])
        return torch.cat(cols, dim=1)

    def at_rest(
        self, u_prev: torch.Tensor, r: torch.Tensor, p_rel: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``C (B, N)`` of a loop at rest at ``r (B, n_y)`` (scaled) with input ``u_prev (B, n_u)``:
        y = r now and over the whole horizon, every error, difference and preview error zero —
        the point of :func:`~rknn_torch.control.diagnostics.rest_gain` and of the pretraining's
        rest-hold rows."""
        e_hist = torch.zeros(r.shape[0], 3, r.shape[1], dtype=r.dtype, device=r.device)
        ahead = r[:, None].expand(-1, max(self.preview_steps, 1), -1)
        return self.build(u_prev, r, r, e_hist, ahead, p_rel)

    def rest_map(self) -> torch.Tensor:
        """``P (L, L)`` (L = ``len(names)``, float64) with Ω° = Ω Pᵀ the features of the loop at
        rest at the reference Ω reads: ``y<q>`` becomes r_q (from ``r<q>`` in the list, else as
        ``y<q>`` + ``e<q>``), every error, difference and preview error 0, ``r<q>`` and
        ``th_<name>`` unchanged — :meth:`at_rest` as a linear map of Ω alone, which the
        offset-free network (:class:`~rknn_torch.control.network.RKNNNetwork`, ``rest_map``)
        evaluates inside every step. ``ValueError`` when a ``y<q>`` has neither ``r<q>`` nor
        ``e<q>`` beside it (then Ω does not say where the reference is)."""
        index = {name: j for j, name in enumerate(self.names)}
        P = torch.zeros(len(self.names), len(self.names), dtype=torch.float64)
        for j, (kind, q, _) in enumerate(self._parsed):
            if kind in ("r", "th"):
                P[j, j] = 1.0
            elif kind == "y":
                if f"r{q}" in index:
                    P[j, index[f"r{q}"]] = 1.0
                elif f"e{q}" in index:
                    P[j, j] = 1.0
                    P[j, index[f"e{q}"]] = 1.0
                else:
                    raise ValueError(
                        f"feature y{q} needs r{q} or e{q} beside it for an offset-free network "
                        f"(its rest point y{q} = r{q}); features: {list(self.names)}"
                    )
        return P


def relative_params(plant, p_hat: torch.Tensor) -> torch.Tensor:
    """``th_<name>`` features of θ̂ ``(B, n_p)``: (θ̂ − θ_nominal) / |θ_nominal| per parameter,
    (θ̂ − 0) where the nominal value is 0. ``(B, n_p)``."""
    nom = plant.nominal_params(1, p_hat.dtype, p_hat.device)
    return (p_hat - nom) / torch.where(nom != 0, nom.abs(), torch.ones_like(nom))
