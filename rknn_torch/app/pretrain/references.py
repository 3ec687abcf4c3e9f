"""The pretraining's references: the operating range, the nominal model's steady states and random
feasible staircases with random steady initial states (phase 1 of :mod:`rknn_torch.app.pretrain`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ...jacobians import batched_jacobian
from ...noise import counter_normal
from ...plants import Plant
from .settings import PretrainSettings

# noise streams of the pretraining draws (the loop uses 1: measurement noise, 2: initial Θ)
STREAM_LEVEL = 11
STREAM_HOLD = 12
STREAM_MIX = 13
STREAM_START = 14
STREAM_PARAMS = 15


def operating_range(plant: Plant, plant_cfg: dict, margin: float) -> tuple[list[float], list[float]]:
    """Per-output [lo, hi] (physical): the hull of the plant's scenario references ± margin·y_scale."""
    Q = plant.n_y
    vals: list[list[float]] = [[] for _ in range(Q)]
    st = plant_cfg.get("staircase") or {}
    for q, lv in enumerate(st.get("levels") or []):
        vals[q].extend(float(v) for v in lv)
    si = plant_cfg.get("sinusoid") or {}
    for q, (o, a) in enumerate(zip(si.get("offset") or [], si.get("amplitude") or [], strict=False)):
        vals[q].extend([float(o) - abs(float(a)), float(o) + abs(float(a))])
    for key in ("constant",):
        for q, v in enumerate((plant_cfg.get(key) or {}).get("value") or []):
            vals[q].append(float(v))
    for q, v in enumerate(plant_cfg.get("uncertain_reference") or []):
        vals[q].append(float(v))
    lo, hi = [], []
    for q in range(Q):
        vq = vals[q] or [plant.y_offset[q]]
        lo.append(min(vq) - margin * plant.y_scale[q])
        hi.append(max(vq) + margin * plant.y_scale[q])
    return lo, hi


def steady_states(
    plant: Plant, y_target: torch.Tensor, iterations: int = 30
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Steady states of the nominal model with outputs ``y_target (M, Q)`` (physical).

    Damped Newton on ``[f(x, u, θ_nom)·T_s; scale_y(g(x)) − scale_y(y)] = 0`` over (x, u_scaled),
    from the plant's documented steady state (needs n_u = n_y). Returns ``x (M, n_x)``,
    ``u (M, R)`` scaled and the residual's max-norm ``(M,)`` (non-finite where Newton failed).
    """
    if plant.n_u != plant.n_y:
        raise ValueError(
            f"pretrain: steady-state levels need n_u = n_y, plant {plant.name} has {plant.n_u}, {plant.n_y}"
        )
    M, dt = y_target.shape[0], y_target.dtype
    x0, u0 = plant.steady_state(M, dt, y_target.device)
    p = plant.nominal_params(M, dt, y_target.device)
    xs = x0.abs() + 1e-2
    nx = plant.n_x
    ys = plant.scale_y(y_target)

    def fn(z: torch.Tensor) -> torch.Tensor:
        x = z[:, :nx] * xs
        u = plant.unscale_u(z[:, nx:])
        return torch.cat([plant.f(x, u, p) * plant.T_s / xs, plant.scale_y(plant.g(x, u)) - ys], dim=1)

    z = torch.cat([x0 / xs, plant.scale_u(u0)], dim=1)
    for _ in range(iterations):
        jac, r = batched_jacobian(fn, z)
        dz = torch.linalg.solve(jac, -r.unsqueeze(-1)).squeeze(-1)
        dz = torch.where(torch.isfinite(dz), dz, torch.zeros_like(dz))
        step = torch.clamp(0.5 / dz.abs().amax(-1, keepdim=True).clamp_min(1e-300), max=1.0)
        z = z + step * dz
    res = fn(z).abs().amax(-1)
    res = torch.where(torch.isfinite(res), res, torch.full_like(res, math.inf))
    return z[:, :nx] * xs, z[:, nx:], res


def counter_uniform(seed: int, env_ids: torch.Tensor, step: int, dim: int, stream: int) -> torch.Tensor:
    """Counter-based uniforms in (0, 1), ``(B, dim)``: environment i's draw does not depend on B."""
    z = counter_normal(seed, env_ids, step, dim, stream=stream)
    return 0.5 * (1.0 + torch.erf(z / math.sqrt(2.0)))


class _LevelSampler:
    """Feasible output levels: uniform in the box, kept where a steady state with inputs inside
    [u_margin, 1 − u_margin] exists (rejection, re-drawn with a new counter)."""

    def __init__(self, plant: Plant, lo, hi, seed: int, env_ids: torch.Tensor, st: PretrainSettings):
        self.plant, self.seed, self.env_ids, self.st = plant, seed, env_ids, st
        self.lo = torch.tensor(lo, dtype=torch.float64)
        self.hi = torch.tensor(hi, dtype=torch.float64)

    def feasible(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x, u, res = steady_states(self.plant, y, self.st.newton_iterations)
        m = self.st.u_margin
        ok = (res < 1e-9) & ((u >= m) & (u <= 1.0 - m)).all(-1)
        return ok, x, u

    def draw(
        self, k: int, around: torch.Tensor | None = None, tries: int = 8
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Level ``k`` of every environment: ``y (B, Q)``, steady ``x (B, n_x)``, ``u (B, R)`` scaled;
        within ``max_jump``·y_scale of ``around (B, Q)`` if given."""
        Q = self.plant.n_y
        B = self.env_ids.shape[0]
        lo, hi = self.lo.expand(B, Q), self.hi.expand(B, Q)
        if around is not None and self.st.max_jump > 0:
            j = self.st.max_jump * torch.tensor(self.plant.y_scale, dtype=torch.float64)
            lo, hi = torch.maximum(lo, around - j), torch.minimum(hi, around + j)
        y = torch.empty(B, Q, dtype=torch.float64)
        x = torch.empty(B, self.plant.n_x, dtype=torch.float64)
        u = torch.empty(B, self.plant.n_u, dtype=torch.float64)
        todo = torch.ones(B, dtype=torch.bool)
        for t in range(tries):
            idx = todo.nonzero().flatten()
            if idx.numel() == 0:
                break
            cand = lo[idx] + (hi[idx] - lo[idx]) * counter_uniform(
                self.seed, self.env_ids[idx], k * 64 + t, Q, STREAM_LEVEL
            )
            ok, xc, uc = self.feasible(cand)
            if t == tries - 1:  # last try: fall back to the documented steady state
                x0, u0 = self.plant.steady_state(int((~ok).sum()), torch.float64)
                cand[~ok], xc[~ok], uc[~ok] = self.plant.g(x0, u0), x0, self.plant.scale_u(u0)
                ok = torch.ones_like(ok)
            y[idx[ok]], x[idx[ok]], u[idx[ok]] = cand[ok], xc[ok], uc[ok]
            todo[idx[ok]] = False
        return y, x, u


@dataclass
class Scenario:
    """Random references and initial states of B environments."""

    reference: torch.Tensor  # (B, T, Q) physical, on the grid n = 0 … T − 1
    x0: torch.Tensor  # (B, n_x) initial (steady) state
    u0: torch.Tensor  # (B, R) its input, scaled


def random_scenario(
    plant: Plant,
    lo,
    hi,
    steps: int,
    seed: int,
    env_ids: torch.Tensor,
    st: PretrainSettings,
    held: torch.Tensor | None = None,
) -> Scenario:
    """Random feasible staircases over ``steps`` (+ margin) and random steady initial states.
    ``st`` with its run lengths resolved (:func:`settings_of`). ``held (B,)``: per environment an
    output whose reference stays at its initial level for the whole run while the others step
    (−1: none; a switch that would leave no feasible steady state with it held keeps every
    level)."""
    if st.hold_min is None or st.hold_max is None:
        raise ValueError(
            "random_scenario: hold_min / hold_max are null; resolve them with settings_of(config)"
        )
    B, Q = env_ids.shape[0], plant.n_y
    T = steps + 64  # covers the horizon (K ≤ 63)
    sampler = _LevelSampler(plant, lo, hi, seed, env_ids, st)
    start = counter_uniform(seed, env_ids, 0, 2, STREAM_START)
    # initial state: a random feasible level's steady state, or the documented one
    y_init, x_init, u_init = sampler.draw(0)
    nominal = start[:, 0] < st.nominal_start
    if bool(nominal.any()):
        xn, un = plant.steady_state(int(nominal.sum()), torch.float64)
        x_init[nominal], u_init[nominal], y_init[nominal] = xn, plant.scale_u(un), plant.g(xn, un)
    ref = torch.empty(B, T, Q, dtype=torch.float64)
    n_at = torch.zeros(B, dtype=torch.long)
    level = y_init.clone()
    k = 1
    at_rest = start[:, 1] < st.start_at_rest
    while bool((n_at < T).any()):
        new, _, _ = sampler.draw(k, around=level)
        mix = counter_uniform(seed, env_ids, k, 2, STREAM_MIX)
        if k == 1:
            new = torch.where(at_rest.unsqueeze(-1), level, new)
        single = mix[:, 0] < st.single_change
        which = (mix[:, 1] * Q).long().clamp(max=Q - 1)  # the output that changes
        if bool(single.any()) and k > 1:
            cand = level.clone()
            cand[torch.arange(B), which] = new[torch.arange(B), which]
            ok, _, _ = sampler.feasible(cand)
            new = torch.where((single & ok).unsqueeze(-1), cand, new)
        if held is not None and bool((held >= 0).any()):
            keep = held >= 0
            cand = new.clone()
            cand[keep, held[keep]] = y_init[keep, held[keep]]
            ok, _, _ = sampler.feasible(cand)
            new = torch.where(keep.unsqueeze(-1), torch.where(ok.unsqueeze(-1), cand, level), new)
        hold = st.hold_min + (
            counter_uniform(seed, env_ids, k, 1, STREAM_HOLD)[:, 0] * (st.hold_max - st.hold_min + 1)
        ).long().clamp(max=st.hold_max - st.hold_min)
        for b in range(B):
            a = int(n_at[b])
            if a < T:
                ref[b, a : a + int(hold[b])] = new[b]
        n_at += hold
        level = new
        k += 1
    return Scenario(reference=ref, x0=x_init, u0=u_init)
