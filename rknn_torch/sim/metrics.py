"""Run metrics, computed from a :class:`~rknn_torch.sim.Trajectory` (schema in the README).

Per output q (physical units), each as ``{"mean": …, "worst": …}`` over the B environments:

    ise                     Σ_n (r_q − y_q)² · T_s            (integral of squared error)
    iae                     Σ_n |r_q − y_q| · T_s
    steady_state_rel_error  mean |r − y| / |r| over the last 20 % of each constant stretch of the
                            reference, worst stretch (absent for references without stretches)
    rmse_late               RMS of r − y over the second half of the run
Per input r:
    du_share_late           mean of |δu| / (|u_NN| + |δu|) over the second half
Per estimated parameter (uncertain cases):
    param_rel_rmse_late     RMS of θ̂ − θ_true over the second half ÷ the parameter's amplitude
For the run:
    nonfinite_steps, bound_violations (applied u outside the bounds), the fault counters,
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


def steady_state_rel_error(
    err: torch.Tensor, r: torch.Tensor, stretches: Sequence[tuple[int, int]], tail: float = 0.2
) -> torch.Tensor:
    """Worst-stretch mean |r − y|/|r| over the last ``tail`` of each stretch: ``(B,)``.

    ``err, r``: ``(B, T)`` for one output; ``stretches``: index ranges of constant reference.
    """
    worst = torch.zeros(err.shape[0], dtype=torch.float64, device=err.device)
    for a, b in stretches:
        a = min(b - 1, a + int((1.0 - tail) * (b - a)))
        if b - a < 1:
            continue
        rel = (err[:, a:b].abs() / r[:, a:b].abs().clamp_min(1e-12)).mean(1)
        worst = torch.maximum(worst, rel.to(torch.float64))
    return worst


def compute_metrics(
    traj: Trajectory,
    plant: Plant,
    stretches: Sequence[tuple[int, int]] = (),
    param_amplitude: Mapping[str, float] | None = None,
    skip_first: int = 1,
) -> dict:
    """All metrics of a run as a JSON-ready dict (see the module docstring).

    ``stretches`` are index ranges of the trajectory over which the reference is constant;
    ``param_amplitude`` the amplitude of each time-varying true parameter; ``skip_first`` drops
    the timing of the first steps (first-call overhead of torch.func) from ``loop_ms``.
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
            m["steady_state_rel_error"] = _agg(steady_state_rel_error(e, traj.r[..., q], stretches))
        out["outputs"][sig.name] = m
    lo = torch.tensor(plant.u_min, dtype=traj.u.dtype)
    hi = torch.tensor(plant.u_max, dtype=traj.u.dtype)
    for j, sig in enumerate(plant.inputs):
        a, d = traj.u_nn[:, half:, j].abs(), traj.du[:, half:, j].abs()
        share = d / (a + d).clamp_min(torch.finfo(a.dtype).tiny)
        out["inputs"][sig.name] = {"du_share_late": _agg(share.mean(1))}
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
    out["nonfinite_steps"] = _agg(traj.counters["nonfinite_steps"] + nonfinite_u)
    out["bound_violations"] = _agg(viol)
    out["counters"] = {k: _agg(v) for k, v in traj.counters.items()}
    times = {k: v[skip_first:] if v.numel() > skip_first else v for k, v in traj.times_ms.items()}
    total = sum(times[k] for k in OPERATIONS)
    loop_ms = {k: {"median": float(times[k].median()), "max": float(times[k].max())} for k in OPERATIONS}
    loop_ms["total"] = {"median": float(total.median()), "max": float(total.max())}
    out["loop_ms"] = loop_ms
    return out


def flatten_metrics(m: Mapping, prefix: str = "") -> dict[str, float]:
    """Nested metrics → ``{"outputs/y1/ise/mean": value, …}`` (for tables and TensorBoard)."""
    flat: dict[str, float] = {}
    for k, v in m.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            flat.update(flatten_metrics(v, key + "/"))
        else:
            flat[key] = float(v)
    return flat
