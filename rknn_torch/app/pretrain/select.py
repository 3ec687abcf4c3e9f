"""The selection (phase 3 of :mod:`rknn_torch.app.pretrain`): the cold start and every candidate in
closed loop on fresh random staircases, the held-output and parameter-shift vetoes, and the
choice of the checkpoint."""

from __future__ import annotations

import math

import torch

from ...control.prior import PriorLaw
from .collecting import early_metrics, make_loop, run_cold_start
from .params import shifted_params
from .references import Scenario, random_scenario
from .settings import PretrainSettings

VALIDATION_ENV_OFFSET = 1_000_000
HELD_ENV_OFFSET = 2_000_000  # the held-output validation loop's environments (validate_held)


def scale_output_weights(theta: torch.Tensor, layout, alpha: float) -> torch.Tensor:
    """Θ with its output weights W multiplied by ``alpha`` (centres and widths kept)."""
    out = theta.clone()
    out[..., : layout.R * layout.S] *= alpha
    return out


def validation_fitness(
    ise: torch.Tensor,
    share: torch.Tensor,
    ise_tol: float = 0.0,
    full_ise: torch.Tensor | None = None,
    worst_tol: float = 0.05,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rank candidates by early metrics ``ise (C, V, Q)``, ``share (C, V, R)`` (row 0 = the cold start).

    Returns ``fitness (C,)`` = mean over inputs of (mean δu share ÷ the cold start's) — 1 for the
    cold start, lower is better — ``ise_ratio (C, Q)`` = ΣISE ÷ the cold start's per output, and
    ``eligible (C,)``: every output's ratio ≤ 1 + ``ise_tol`` (a candidate may not buy a lower δu
    share with a larger tracking error) and, with ``full_ise (C, V, Q)`` (the ISE over the whole
    validation run), no environment's ISE of any output above (1 + ``worst_tol``) × the cold
    start's in that environment (+ ``worst_tol`` × the cold start's mean over the environments):
    a warm start must not trade a better mean for a worse case.
    """
    tiny = torch.finfo(ise.dtype).tiny
    ratio = ise.sum(1) / ise[0].sum(0).clamp_min(tiny)
    fitness = (share.mean(1) / share[0].mean(0).clamp_min(tiny)).mean(-1)
    eligible = (ratio <= 1.0 + ise_tol).all(-1) & torch.isfinite(fitness)
    if full_ise is not None:
        # the slack is relative to the environment's own cold ISE, plus the same fraction of the
        # cold start's mean over the environments: an environment the cold start tracks almost
        # perfectly (a staircase starting at rest) does not veto a candidate over a rounding error
        cold = full_ise[:1]
        worst = full_ise <= (1.0 + worst_tol) * cold + worst_tol * cold.mean(1, keepdim=True) + tiny
        eligible &= worst.flatten(1).all(-1) & torch.isfinite(full_ise).flatten(1).all(-1)
    return fitness, ratio, eligible


def held_excess(full: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
    """``(C,)`` each candidate's largest relative excess over the cold start (row 0) of ``full
    (C, n, Q)`` (whole-run ISE) in the output each environment holds (``held (n,)``, −1: none):
    the held output's ISE is its coupling error, small beside a stepping output's, so it is
    compared with the cold start's in the same environment, plus the cold start's mean over the
    environments that hold the same output (as :func:`validation_fitness` does over all
    environments: one whose reference hardly moves does not veto on round-off; per output, since
    outputs have their own units). 0 where no environment holds an output."""
    envs = (held >= 0).nonzero().flatten()
    if envs.numel() == 0:
        return torch.zeros(full.shape[0], dtype=full.dtype)
    q = held[envs]
    h = full[:, envs, q]  # (C, m)
    cold = h[0]
    mean = torch.stack([cold[q == j].mean() for j in q.tolist()])  # (m,) the same output's mean
    tiny = torch.finfo(full.dtype).tiny
    return ((h - cold) / (cold + mean).clamp_min(tiny)).amax(-1)


def _worst_excess(full: torch.Tensor, k: int) -> float:
    """Candidate k's largest whole-run ISE excess over the cold start (row 0) of ``full (C, n, Q)``,
    relative to each environment's cold ISE plus the cold mean (as :func:`validation_fitness`)."""
    return float(((full[k] - full[0]) / (full[0] + full[0].mean(0)).clamp_min(1e-300)).max())


def _ise_failures(ratio: torch.Tensor, excess: float, st: PretrainSettings, prefix: str = "") -> list[str]:
    """The ISE tests of :func:`validation_fitness` a candidate fails (early ISE ratio per output
    ``ratio (Q,)``, worst-environment ``excess``), as the summary's words, each after ``prefix``."""
    out = []
    if bool((ratio > 1.0 + st.select_ise_tol).any()):
        out.append(f"{prefix}early ISE above the cold start's")
    if not excess <= st.select_worst_tol:
        out.append(f"{prefix}worse in one environment by more than {100 * st.select_worst_tol:g} %")
    return out


def _estimating(plain: dict, estimate: list[str]) -> dict:
    """``plain`` with the parameter estimator on for ``estimate`` (the uncertain case's list)."""
    return {**plain, "case": {**plain["case"], "estimate": estimate}}


def _run_candidates(
    plain, plant, scen, ids, cands, st, tick, base_plain=None, params=None, base_cold=None, prior_net=None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Every candidate Θ of ``cands`` in one closed loop on the validation scenario (environment
    ids ``ids`` (n,)), with ``params (n, n_p)`` the truth's parameters (None: nominal). Returns the
    early ISE ``(C, n, Q)``, early δu share ``(C, n, R)`` and whole-run ISE ``(C, n, Q)`` — with
    ``base_plain``, a row 0 more: the configured network's cold start in a loop of its own on the
    same references and environment ids — and that row's Θ (None without ``base_plain``; given as
    ``base_cold``, not drawn again). With ``prior_net`` = (features, S, T_c) the candidates are
    prior laws of that network (Θ_p), each added to ``plain``'s network's cold start (the one
    :func:`run_cold_start` draws, as for ``base_plain``'s row; returned as that Θ)."""
    n, C = ids.shape[0], len(cands)
    rep = Scenario(reference=scen.reference.repeat(C, 1, 1), x0=scen.x0.repeat(C, 1), u0=scen.u0.repeat(C, 1))
    theta0 = torch.cat([c.expand(n, -1) for c in cands]).to(torch.float64)
    rep_params = None if params is None else params.repeat(C, 1)
    prior = None
    if prior_net is not None:  # Θ_p per environment, added to the cold start the reference row runs
        prior = PriorLaw.build(plant, prior_net[0], prior_net[1], theta0, prior_net[2])
        if base_cold is None:
            base_cold = run_cold_start(make_loop(plain, plant, scen, ids, None).controller)
        theta0 = base_cold.expand(n * C, -1).clone()
    traj = make_loop(plain, plant, rep, ids.repeat(C), theta0, rep_params, prior=prior).run(
        st.validate_steps, progress=tick
    )
    em = early_metrics(traj, plant.T_s)
    ise = em["ise"].reshape(C, n, -1)
    share = em["du_share"].reshape(C, n, -1)
    full = early_metrics(traj, plant.T_s, ise_steps=st.validate_steps)["ise"].reshape(C, n, -1)  # whole run
    if base_plain is None:
        return ise, share, full, (base_cold if prior_net is not None else None)
    if base_cold is None:
        base_cold = run_cold_start(make_loop(base_plain, plant, scen, ids, None).controller)
    base = make_loop(base_plain, plant, scen, ids, base_cold.expand(n, -1).clone(), params)
    bt = base.run(st.validate_steps, progress=tick)
    bem = early_metrics(bt, plant.T_s)
    ise = torch.cat([bem["ise"][None], ise])
    share = torch.cat([bem["du_share"][None], share])
    full = torch.cat([early_metrics(bt, plant.T_s, ise_steps=st.validate_steps)["ise"][None], full])
    return ise, share, full, base_cold


def select_checkpoint(
    plain,
    plant,
    lo,
    hi,
    st,
    seed,
    cold_theta,
    fits,
    layout,
    writer,
    tick,
    pi_theta=None,
    base_plain=None,
    prior_net=None,
) -> tuple[torch.Tensor, dict]:
    """Pick the checkpoint by closed loop on fresh random staircases (nominal-model truth; with
    ``validate_param_shift`` > 0 also with the uncertain parameters shifted, as a veto).

    The cold start and the candidates Θ_α (the fit with W·α, α in ``select_scales``) run side by
    side on the same references and initial states (same environment ids, so the same noise); the
    eligible one (:func:`validation_fitness`) with the lowest early δu share is kept — the cold
    start's own weights if no candidate beats them (then a warm start changes nothing, and the
    summary says so). With ``base_plain`` (the PI start enlarged the network) the reference row is
    the *configured* network's cold start — what a run without ``controller.init`` does — run as a
    loop of its own on the same references and environment ids; the enlarged network's cold start
    is one more candidate. With ``validate_held`` > 0 the candidates also run on staircases that
    each hold one output, as a veto (:func:`held_excess`). With ``prior_net`` = (features, S, T_c)
    every candidate is a prior law's Θ_p of that network (``pretrain.prior``), added to the cold
    start of ``plain``'s network: the first, the cold start's W = 0, is the cold start itself.
    """
    n = st.validate_batch
    scales = list(st.select_scales)
    ids = torch.arange(n) + VALIDATION_ENV_OFFSET
    scen = random_scenario(plant, lo, hi, st.validate_steps, seed, ids, st)
    theta = fits[0][1]
    kw = {} if prior_net is None else {"prior_net": prior_net}
    names = ["cold" if base_plain is None else "cold, enlarged network"]
    names += ["pi (unfitted)"] if pi_theta is not None else []
    cold = cold_theta.to(theta)
    if prior_net is not None:  # as a prior, W = 0 (Δ_p = 0): the cold start itself, whatever weight_scale
        cold = scale_output_weights(cold, layout, 0.0)
    cands = [cold] + ([pi_theta.to(theta)] if pi_theta is not None else [])
    alphas: list[float | None] = [None] * len(cands)
    for start, th in fits:  # the fit from each start, its output weights scaled by each α
        tag = f"fit from {start}" if len(fits) > 1 else "fit"
        for a in scales:
            names.append(f"{tag}, W x {a:g}")
            cands.append(scale_output_weights(th, layout, a))
            alphas.append(a)
    ise, share, full, base_cold = _run_candidates(
        plain, plant, scen, ids, cands, st, tick, base_plain=base_plain, **kw
    )
    shift = st.validate_param_shift
    shifted = None
    if shift > 0:  # the same loops, the truth's uncertain parameters toward the ends of their range
        est = list(plain["plant"]["uncertain_estimate"])
        shifted = _run_candidates(
            _estimating(plain, est),
            plant,
            scen,
            ids,
            cands,
            st,
            tick,
            base_plain=None if base_plain is None else _estimating(base_plain, est),
            params=shifted_params(plant, plain["plant"]["uncertain"], shift, ids),
            base_cold=base_cold,
            **kw,
        )
    h_excess = None
    if st.validate_held > 0:  # the same candidates on staircases that each hold one output
        h_ids = torch.arange(st.validate_held) + HELD_ENV_OFFSET
        held = torch.arange(st.validate_held) % plant.n_y
        h_scen = random_scenario(plant, lo, hi, st.validate_steps, seed, h_ids, st, held)
        h_full = _run_candidates(
            plain, plant, h_scen, h_ids, cands, st, tick, base_plain=base_plain, base_cold=base_cold, **kw
        )[2]
        h_excess = held_excess(h_full, held)
    C = len(names)
    if base_cold is not None and prior_net is None:  # row 0: the configured network's cold start
        names.insert(0, "cold")
        cands.insert(0, base_cold)
        alphas.insert(0, None)
        C += 1
    fit, ratio, eligible = validation_fitness(ise, share, st.select_ise_tol, full, st.select_worst_tol)
    eligible &= fit <= 1.0 - st.select_min_gain
    if h_excess is not None:
        eligible &= h_excess <= st.select_worst_tol
    if shifted is not None:  # a veto: no worse than the cold start with the parameters shifted either
        s_ise, s_share, s_full, _ = shifted
        _, s_ratio, s_ok = validation_fitness(s_ise, s_share, st.select_ise_tol, s_full, st.select_worst_tol)
        eligible &= s_ok
    eligible[0] = True
    ranked = torch.where(eligible, fit, torch.full_like(fit, math.inf))
    best = int(ranked.argmin())  # the cold start (row 0) wins ties and is kept if nothing beats it
    rows = []
    for k in range(C):
        excess = _worst_excess(full, k)
        why = _ise_failures(ratio[k], excess, st)  # every test the candidate fails
        if shifted is not None:
            s_excess = _worst_excess(s_full, k)
            why += _ise_failures(s_ratio[k], s_excess, st, "with the uncertain parameters shifted, ")
        if h_excess is not None and not h_excess[k] <= st.select_worst_tol:
            why.append(
                f"holds an output worse by more than {100 * st.select_worst_tol:g} % while the others step"
            )
        if not fit[k] <= 1.0 - st.select_min_gain:
            why.append(f"δu share not {100 * st.select_min_gain:g} % below the cold start's")
        if not why:
            why.append("a non-finite metric")
        rows.append(
            {
                "candidate": names[k],
                "fitness": float(fit[k]),
                "ise_ratio": ratio[k].tolist(),
                "eligible": bool(eligible[k]),
                "ise": ise[k].mean(0).tolist(),
                # eligible needs this ≤ select_worst_tol (see validation_fitness)
                "worst_excess": excess,
                "why": "" if bool(eligible[k]) else "; ".join(why),
                "du_share": share[k].mean(0).tolist(),
            }
        )
        if h_excess is not None:
            rows[-1]["held_excess"] = float(h_excess[k])
        if shifted is not None:
            rows[-1]["shifted_ise_ratio"] = s_ratio[k].tolist()
            rows[-1]["shifted_worst_excess"] = s_excess
        if writer is not None:
            writer.add_scalar("validate/fitness", float(fit[k]), k)
    return cands[best], {"candidates": rows, "chosen": rows[best]["candidate"], "alpha": alphas[best]}
