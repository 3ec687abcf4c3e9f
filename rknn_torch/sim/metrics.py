"""Run metrics, computed from a :class:`~rknn_torch.sim.Trajectory` (docs/configuration.md).

Per output q (physical units), each as ``{"mean": …, "worst": …}`` over the B environments:

    ise                     Σ_n (r_q − y_q)² · T_s            (integral of squared error)
    iae                     Σ_n |r_q − y_q| · T_s
    steady_state_rel_error  mean |r − y| / |r| over the last 20 % of each constant stretch of the
                            reference, the window ending ``lead`` steps before the next switch (a
                            controller with preview moves K steps early), worst stretch; absent for
                            references without constant stretches (sinusoids)
    rmse_late               RMS of r − y over the second half of the run
    ise_per_stretch         [ise of stretch 0, 1, …]: the ISE over each constant stretch of the
                            reference separately (stretch k ≥ 1 starts at the k-th set-point change);
                            absent for references without constant stretches
For all outputs together:
    ise_per_stretch_scaled  [ise of stretch 0, 1, …] of the whole error vector in the controller's
                            scaled coordinates, Σ_q Σ_n ((r_q − y_q) / y_scale_q)² · T_s over each
                            constant stretch: one number per set-point change for the whole
                            plant, in which an output held while another steps counts with its
                            (small) coupling error instead of forming a ratio of its own; absent
                            for references without constant stretches
Per input r:
    du_share_late           mean of |δu| / (|u_NN| + |δu|) over the second half (0 where both are
                            0; steps with a non-finite value left out); absent for a controller
                            without a network (a baseline)
    du_share_early_unsaturated
                            the same share over the first 20 % of the run, counted only over the
                            steps where no input is at a bound (a saturated step's δu pushes past
                            the bound and says nothing about the network); 0 if there is none
    saturated_share         fraction of the steps with the applied input at one of its bounds
Per estimated parameter (uncertain cases):
    param_rel_rmse_late     RMS of θ̂ − θ_true over the second half ÷ the parameter's amplitude
For the run:
    nonfinite_steps, nonfinite_envs (its mean: the share of environments with any), bound_violations
    (applied u outside the bounds), the fault counters,
    unrecovered (1 for an environment still failing at the end: a non-finite step in the last
    10 % of the run, or an input at a bound over all of it with an output more than 1 % off),
    loop_ms {op: {median, max}} per Table 3 operation and total, batch, steps.

"worst" is the maximum over environments (every metric here is "lower is better").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from ..control.protocol import OPERATIONS
from ..plants.base import Plant
from .trajectory import Trajectory


def _agg(v: torch.Tensor) -> dict[str, float]:
    """``(B,)`` → mean and worst (max) over environments."""
    v = v.to(torch.float64)
    return {"mean": float(v.mean()), "worst": float(v.max())}


def _per_stretch(sq: torch.Tensor, stretches: Sequence[tuple[int, int]], dt: float) -> dict[str, list[float]]:
    """``sq (B, T)`` squared errors → the ISE over each stretch, mean and worst over environments."""
    per = [sq[:, a:b].sum(1) * dt for a, b in stretches]
    return {"mean": [float(v.mean()) for v in per], "worst": [float(v.max()) for v in per]}


def steady_state_rel_error(
    err: torch.Tensor,
    r: torch.Tensor,
    stretches: Sequence[tuple[int, int]],
    tail: float = 0.2,
    lead: int = 0,
) -> torch.Tensor:
    """Worst-stretch mean |r − y|/|r| over the last ``tail`` of each stretch: ``(B,)``.

    ``err, r``: ``(B, T)`` for one output; ``stretches``: index ranges of constant reference. The
    window of a stretch followed by another ends ``lead`` steps before the switch: a controller
    that sees the reference K steps ahead (``controller.preview``) starts moving there, which is
    anticipation, not a steady-state error. The window keeps at least one step.
    """
    worst = torch.zeros(err.shape[0], dtype=torch.float64, device=err.device)
    T = err.shape[1]
    for a, b in stretches:
        end = b - lead if b < T else b
        end = max(a + 1, end)
        start = min(end - 1, a + int((1.0 - tail) * (end - a)))
        if end - start < 1:
            continue
        rel = (err[:, start:end].abs() / r[:, start:end].abs().clamp_min(1e-12)).mean(1)
        worst = torch.maximum(worst, rel.to(torch.float64))
    return worst


def at_bound(u: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``(B, T, R)`` bool: the applied input within 1e-9 of its range from a bound."""
    tol = 1e-9 * (hi - lo).abs()
    return (u <= lo + tol) | (u >= hi - tol)


def du_share(u_nn: torch.Tensor, du: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
    """``(B,)`` mean of |δu| / (|u_NN| + |δu|) over the steps of ``(B, T)`` where it is finite
    (and ``keep (B, T)`` is true); 0 where both are 0 or no step counts."""
    a, d = u_nn.abs(), du.abs()
    share = d / (a + d).clamp_min(torch.finfo(a.dtype).tiny)
    use = torch.isfinite(share) if keep is None else torch.isfinite(share) & keep
    return torch.where(use, share, torch.zeros_like(share)).sum(1) / use.sum(1).clamp_min(1)


def compute_metrics(
    traj: Trajectory,
    plant: Plant,
    stretches: Sequence[tuple[int, int]] = (),
    param_amplitude: Mapping[str, float] | None = None,
    skip_first: int = 1,
    lead: int = 0,
) -> dict:
    """All metrics of a run as a JSON-ready dict (see the module docstring).

    ``stretches`` are index ranges of the trajectory over which the reference is constant;
    ``param_amplitude`` the amplitude of each time-varying true parameter; ``skip_first`` drops
    the timing of the first steps (first-call overhead of torch.func) from ``loop_ms``; ``lead``
    the steps before a switch the steady-state window leaves out (the horizon K).
    """
    T = traj.t.shape[0]
    half = T // 2
    err = traj.r - traj.y  # (B, T, Q)
    dt = plant.T_s
    out: dict = {"batch": int(err.shape[0]), "steps": int(T), "outputs": {}, "inputs": {}}
    for q, sig in enumerate(plant.outputs):
        e = err[..., q]
        m = {
            "ise": _agg((e * e).sum(1) * dt),
            "iae": _agg(e.abs().sum(1) * dt),
            "rmse_late": _agg((e[:, half:] ** 2).mean(1).sqrt()),
        }
        if stretches:
            m["steady_state_rel_error"] = _agg(
                steady_state_rel_error(e, traj.r[..., q], stretches, lead=lead)
            )
            m["ise_per_stretch"] = _per_stretch(e**2, stretches, dt)
        out["outputs"][sig.name] = m
    if stretches:
        es = err / plant.as_tensor(plant.y_scale, err)
        out["ise_per_stretch_scaled"] = _per_stretch((es * es).sum(-1), stretches, dt)
    lo = torch.tensor(plant.u_min, dtype=traj.u.dtype)
    hi = torch.tensor(plant.u_max, dtype=traj.u.dtype)
    sat = at_bound(traj.u, lo, hi)  # (B, T, R)
    early = max(1, T // 5)
    free = ~sat[:, :early].any(-1)  # (B, early): no input at a bound
    for j, sig in enumerate(plant.inputs):
        out["inputs"][sig.name] = {
            "du_share_late": _agg(du_share(traj.u_nn[:, half:, j], traj.du[:, half:, j])),
            "du_share_early_unsaturated": _agg(
                du_share(traj.u_nn[:, :early, j], traj.du[:, :early, j], free)
            ),
            "saturated_share": _agg(sat[..., j].to(torch.float64).mean(1)),
        }
    if traj.estimated:
        out["params"] = {}
        amp = dict(param_amplitude or {})
        for j, name in enumerate(traj.estimated):
            d = traj.theta_hat[:, half:, j] - traj.theta_true[:, half:, j]
            rmse = (d * d).mean(1).sqrt()
            entry = {"rmse_late": _agg(rmse)}
            if amp.get(name):
                entry["param_rel_rmse_late"] = _agg(rmse / abs(amp[name]))
            out["params"][name] = entry
    span = (hi - lo).abs()
    viol = ((traj.u < lo - 1e-9 * span) | (traj.u > hi + 1e-9 * span)).any(-1).sum(1)
    nonfinite_u = (~torch.isfinite(traj.u)).any(-1).sum(1)
    nonfinite = traj.counters["nonfinite_steps"] + nonfinite_u
    out["nonfinite_steps"] = _agg(nonfinite)
    out["nonfinite_envs"] = _agg((nonfinite > 0).to(torch.float64))  # mean: the share of environments
    out["unrecovered"] = _agg(unrecovered(traj, sat))
    out["bound_violations"] = _agg(viol)
    out["counters"] = {k: _agg(v) for k, v in traj.counters.items()}
    times = {k: v[skip_first:] if v.numel() > skip_first else v for k, v in traj.times_ms.items()}
    total = sum(times[k] for k in OPERATIONS)
    loop_ms = {k: {"median": float(times[k].median()), "max": float(times[k].max())} for k in OPERATIONS}
    loop_ms["total"] = {"median": float(total.median()), "max": float(total.max())}
    out["loop_ms"] = loop_ms
    return out


def unrecovered(traj: Trajectory, sat: torch.Tensor, tail: float = 0.1) -> torch.Tensor:
    """``(B,)`` 1.0 for an environment still failing at the end of the run (module docstring): a
    non-finite objective, input or output in the last ``tail`` of the run, or an input at a bound
    over all of it while an output is more than 1 % off its reference."""
    T = traj.t.shape[0]
    k = max(1, int(round(tail * T)))
    F = traj.F[:, -k:]
    # NaN F means "no objective" for a controller without one: only ±Inf or a NaN amid finite values counts
    has_objective = torch.isfinite(traj.F).any(1, keepdim=True)
    bad_f = ((~torch.isfinite(F)) & has_objective).any(1)
    bad_uy = (~torch.isfinite(traj.u[:, -k:])).any((1, 2)) | (~torch.isfinite(traj.y[:, -k:])).any((1, 2))
    off = ((traj.r[:, -k:] - traj.y[:, -k:]).abs() / traj.r[:, -k:].abs().clamp_min(1e-12)).amax(1).amax(-1)
    parked = sat[:, -k:].all(1).any(-1) & (off > 0.01)
    return (bad_f | bad_uy | parked).to(torch.float64)


def flatten_metrics(m: Mapping, prefix: str = "") -> dict[str, float]:
    """Nested metrics → ``{"outputs/y1/ise/mean": value, …}`` (for tables and TensorBoard)."""
    flat: dict[str, float] = {}
    for k, v in m.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            flat.update(flatten_metrics(v, key + "/"))
        elif isinstance(v, int | float) and not isinstance(v, bool):
            flat[key] = float(v)
        # lists (a grid's rows, warnings) and strings (the run's name) are no scalar metrics
    return flat
