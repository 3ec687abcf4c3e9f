"""``pretrain(cfg, out_dir)``: the three phases of :mod:`rknn_torch.app.pretrain` in order, and the
checkpoint they write."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from ...checkpoint import check_not_source, load_controller, save_controller
from ...control import RKNNController
from ...control.diagnostics import rest_gain
from ...control.prior import PriorLaw
from ...plants import Plant, make_plant
from ...plants.steady import slowest_time_constant
from ...sim import Trajectory
from .checks import validate_pretrain
from .collecting import collect, early_metrics, make_loop, run_cold_start
from .fit import Imitation, RestHold, imitation_beta, imitation_targets, pooled_lm, pooled_loss, rest_features
from .params import collect_shift, collected_params, param_features, param_note
from .references import operating_range, random_scenario
from .select import select_checkpoint
from .settings import PretrainSettings, resolve_run_lengths, settings_of
from .summary import format_summary


def _plain(cfg: Any) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    return dict(cfg)


def check_own_source(cfg: DictConfig | dict, out_dir: str | Path) -> None:
    """The pretraining writes ``<out_dir>/controller.pt``: never over the checkpoint it starts
    from (``controller.init``); :class:`ConfigError` before anything is written."""
    check_not_source(
        Path(out_dir) / "controller.pt",
        {"controller.init": _plain(cfg)["controller"].get("init")},
        "the pretraining",
    )


def pretrain(cfg: DictConfig | dict, out_dir: str | Path, quiet: bool = False) -> Path:
    """Pretrain Θ on the nominal model (:mod:`rknn_torch.app.pretrain`); returns the checkpoint's path."""
    plain = _plain(cfg)
    check_own_source(plain, out_dir)
    validate_pretrain(plain)
    # the checkpoint's config records the lengths the pretraining ran with
    plain["pretrain"] = resolve_run_lengths(plain["pretrain"], plain["plant"])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    if plain.get("threads"):
        torch.set_num_threads(int(plain["threads"]))
    try:
        return _pretrain(plain, out_dir, quiet)
    finally:
        torch.set_num_threads(threads)


def _hold_note(plant: Plant, st: PretrainSettings) -> str | None:
    """A line for the summary when the reference holds are all shorter than the plant's slowest
    open-loop time constant at its documented steady state: the fit then never sees a settled
    level (on the three tanks such a fit holds y2 worse while y1 steps than one of longer holds,
    docs/pretraining.md). None otherwise, or where the time constant cannot be computed."""
    try:
        tau = slowest_time_constant(plant, *plant.steady_state(1, torch.float64)) / plant.T_s
    except Exception:  # noqa: BLE001 - a note only: a plant whose linearisation fails gets none
        return None
    # an integrating mode (|Re λ| ~ 0) never settles: no hold length would help, so no note
    if not (math.isfinite(tau) and st.hold_max < tau < 1e9):
        return None
    return (
        f"note: every reference hold (at most pretrain.hold_max = {st.hold_max} steps) is shorter than the "
        f"plant's slowest open-loop time constant ({tau:.0f} steps at its documented steady state), so the "
        "fit sees no settled level; set plant.pretrain_hold (or pretrain.hold_max) and plant.pretrain_steps "
        "above it (docs/pretraining.md)"
    )


def _pretrain(plain: dict, out_dir: Path, quiet: bool) -> Path:
    st = settings_of(plain)
    plant = make_plant(plain["plant"]["name"])
    seed = int(plain["seed"])
    hold_note = _hold_note(plant, st)
    lo, hi = operating_range(plant, plain["plant"], st.range_margin)
    lo = list(st.r_min) if st.r_min is not None else lo
    hi = list(st.r_max) if st.r_max is not None else hi
    log = plain["logger"]
    writer = None
    if log["tensorboard"]:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(log_dir=str(out_dir / "tb"))
    bar = None
    n_fits = 2 if st.fit_start == "pi" else 1  # the PI start fits from the cold start and from the PI law
    n_val = 2 if st.fit_start == "pi" else 1  # … and validates against the configured network's cold start
    # … and again with the parameters shifted, and on the held-output staircases
    n_val *= 1 + (st.validate_param_shift > 0) + (st.validate_held > 0)
    total = st.rounds * (st.steps + n_fits * st.fit_iterations) + (
        n_val * st.validate_steps if st.validate_batch else 0
    )
    if log["progress"] and not quiet:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"pretrain {plant.name}", unit="it", leave=False)

    def tick(_=None) -> None:
        if bar is not None:
            bar.update(1)

    wall = time.perf_counter()
    env_ids = torch.arange(st.batch)
    theta_start = None
    pi_theta = None
    beta = imitation_beta(st, plain["plant"])
    gamma = st.fit_rest_hold
    shift = collect_shift(st, plain["plant"])
    network_note = None
    base_plain = None  # the configured network, when the PI start enlarges it
    if st.fit_start == "pi":  # the network the PI law needs (the checkpoint carries it)
        from ...control.features import preview_features
        from ...control.pid_embedding import embed_pi, features_for_pi

        cc = plain["controller"]
        S = max(int(cc["neurons"]), 2 * plant.n_y, int(plain["plant"].get("pretrain_neurons") or 0))
        feats = list(features_for_pi(plant, cc["features"]))
        preview = st.preview_features
        preview = bool(plain["plant"].get("pretrain_preview", False)) if preview is None else preview
        if preview and cc["preview"]:
            feats += [f for f in preview_features(plant.n_y, int(cc["horizon"])) if f not in feats]
        if shift > 0:  # the drawn parameters, which the network must tell apart (collect_param_shift)
            feats += [f for f in param_features(plain["plant"]["uncertain"]) if f not in feats]
        if S != cc["neurons"] or feats != list(cc["features"] or plant.controller_features()):
            network_note = f"network for the PI start: S = {S} neurons, features {feats}"
            base_plain = plain
        if st.prior:  # the candidates run the configured network with the prior added
            base_plain = plain
            note = f"a frozen offset-free prior law of S = {S} neurons, features {feats}, added to the cold start"
            network_note = f"{network_note}; {note}" if network_note else note
        plain = {**plain, "controller": {**cc, "neurons": S, "features": feats}}
        pi_theta = embed_pi(plant, feats, S, T_c=float(cc["T_c"]), sigma=float(cc["sigma0"]))
        if not plain["controller"]["init"]:
            theta_start = pi_theta.expand(st.batch, -1).clone()
    if plain["controller"]["init"]:
        feats = tuple(plain["controller"]["features"] or plant.controller_features())
        ck = load_controller(
            plain["controller"]["init"], plant.name, feats, plain["controller"]["neurons"], st.batch
        )
        theta_start = ck["theta"]
    summary: dict[str, Any] = {
        "plant": plant.name,
        "range": {"lo": lo, "hi": hi},
        "network": {"neurons": plain["controller"]["neurons"], "features": plain["controller"]["features"]},
        "rounds": [],
    }
    if network_note:
        summary["network_note"] = network_note
    if hold_note:
        summary["hold_note"] = hold_note
    theta = None
    cold_theta = None
    step_base, fit_base = 0, 0
    for rnd in range(st.rounds):
        if bar is not None:
            bar.set_description(f"pretrain {plant.name}: collect {rnd + 1}/{st.rounds}")
        scen = random_scenario(plant, lo, hi, st.steps, seed + 7919 * rnd, env_ids, st)
        theta0 = theta_start if theta is None else theta.expand(st.batch, -1).clone()
        params = (
            collected_params(plant, plain["plant"]["uncertain"], shift, seed + 7919 * rnd, env_ids)
            if shift > 0
            else None
        )
        loop = make_loop(plain, plant, scen, env_ids, theta0, params, known=True)
        ctrl = loop.controller
        fit_net = ctrl.network  # what the fit fits: the network's weights, or the prior's
        if st.prior:
            T_c = float(plain["controller"]["T_c"])
            fit_net = PriorLaw.build(
                plant, ctrl.features.names, ctrl.network.layout.S, ctrl.theta[:1], T_c
            ).network
        if cold_theta is None:  # what a run with this network draws without a warm start
            own = theta_start is None or pi_theta is not None
            cold_theta = run_cold_start(ctrl) if own else theta_start[:1].clone()
        tc = time.perf_counter()
        traj, samples = collect(loop, st.steps, progress=tick)
        t_collect = time.perf_counter() - tc
        em = early_metrics(traj, plant.T_s, ise_steps=st.steps)
        if writer is not None:
            _log_collect(writer, traj, step_base)
        step_base += st.steps
        # the fit's samples (a random subsample) and its start: the best candidate on them
        if bar is not None:
            bar.set_description(f"pretrain {plant.name}: fit {rnd + 1}/{st.rounds}")
        tf = time.perf_counter()
        M = len(samples)
        gen = torch.Generator().manual_seed(seed + rnd)
        idx = torch.randperm(M, generator=gen)[: st.fit_samples] if 0 < st.fit_samples < M else None
        prob, c = samples.problem(ctrl, idx)
        imitation = Imitation(imitation_targets(prob), beta) if beta > 0 else None
        rest = None  # the rest-hold rows: the same samples, at rest at their references
        if gamma > 0:
            rest = RestHold(rest_features(ctrl.features, plant, c, prob.r, prob.p), c[:, : plant.n_u], gamma)
        # candidates: [each environment's final Θ (fit_start=best)], the cold start, the previous fit
        finals = [ctrl.theta] if st.fit_start == "best" else []
        extra = [t.to(ctrl.theta) for t in (pi_theta, theta) if t is not None]
        cands = torch.cat([*finals, cold_theta.to(ctrl.theta), *extra])
        n_fin = finals[0].shape[0] if finals else 0
        scores = pooled_loss(fit_net, prob, c, cands, imitation, rest)
        scores = torch.where(torch.isfinite(scores), scores, torch.full_like(scores, math.inf))
        best = int(scores.argmin())
        starts = [best]
        if pi_theta is not None and theta is None and best != n_fin + 1:
            starts.append(n_fin + 1)  # the PI start: a second fit that begins at the PI law

        def fit_cb(it: int, h: dict, base=fit_base) -> None:
            tick()
            if writer is not None:
                writer.add_scalar("fit/loss", h["loss"], base + it)
                writer.add_scalar("fit/mu", h["mu"], base + it)
                writer.add_scalar("fit/accepted", h["accepted"], base + it)

        fits = []  # (start name, Θ, start loss, final loss, iterations)
        for k in starts:
            fit = pooled_lm(
                fit_net,
                prob,
                c,
                cands[k : k + 1],
                st.fit_iterations,
                mu0=st.fit_mu0,
                damping_floor=plain["controller"]["lm"]["damping_floor"],
                tol=st.fit_tol,
                callback=fit_cb,
                imitation=imitation,
                rest=rest,
            )
            if bar is not None:  # early stop: keep the bar's total honest
                bar.update(st.fit_iterations - len(fit.history))
            fit_base += st.fit_iterations
            start_loss = float(scores[k])
            final = fit.history[-1]["loss"] if fit.history else start_loss
            fits.append(
                (_start_name(k, n_fin, pi_theta is not None), fit.theta, start_loss, final, len(fit.history))
            )
        best_fit = min(fits, key=lambda f: f[3])
        theta = best_fit[1]
        cold_loss = float(scores[n_fin])
        summary["rounds"].append(
            {
                "collect_s": t_collect,
                "fit_s": time.perf_counter() - tf,
                "samples": M,
                "fit_samples": int(c.shape[0]),
                "fit_imitation": beta,
                "fit_rest_hold": gamma,
                "fits": [
                    {"start": f[0], "loss_start": f[2], "loss_final": f[3], "fit_iterations": f[4]}
                    for f in fits
                ],
                "start": best_fit[0],
                "loss_cold": cold_loss,
                "loss_start": best_fit[2],
                "loss_final": best_fit[3],
                "fit_iterations": best_fit[4],
                "collect_ise_mean": em["ise"].mean(0).tolist(),
                "nonfinite_steps": int(traj.counters["nonfinite_steps"].sum()),
            }
        )
    assert theta is not None and cold_theta is not None
    if st.validate_batch:
        if bar is not None:
            bar.set_description(f"pretrain {plant.name}: validate")
        prior_net = None
        if st.prior:  # the candidates are priors of the enlarged network, added to the configured one
            cc = plain["controller"]
            prior_net = (tuple(ctrl.features.names), int(cc["neurons"]), float(cc["T_c"]))
        theta, summary["validation"] = select_checkpoint(
            base_plain if st.prior else plain,
            plant,
            lo,
            hi,
            st,
            seed,
            cold_theta,
            [(f[0], f[1]) for f in fits],
            ctrl.network.layout,
            writer,
            tick,
            pi_theta,
            None if st.prior else base_plain,
            prior_net,
        )
        chosen = summary["validation"]["chosen"]
        if chosen == "cold" and base_plain is not None:  # the configured network's own cold start
            plain = base_plain
            summary["network"] = {
                "neurons": plain["controller"]["neurons"],
                "features": plain["controller"]["features"],
            }
            if st.prior:  # row 0 was the prior 0 added to it: its Θ is the cold start a run draws
                from ..runner import rknn_config

                theta = run_cold_start(RKNNController(plant, rknn_config(plain), batch=1))
        summary["warm_equals_cold"] = chosen == "cold"
        summary["verdict"] = (
            "no candidate beat the cold start: the checkpoint holds the cold start's weights "
            "(warm start = cold start)"
            if chosen == "cold"
            else f"kept: {chosen}"
        )
    if shift > 0:  # after the selection: the saved network's features
        summary["param_note"] = param_note(plant, plain, shift)
    wall = time.perf_counter() - wall
    if bar is not None:
        bar.close()
    summary["wall_s"] = wall
    from ..runner import rknn_config

    feats = tuple(plain["controller"]["features"] or plant.controller_features())
    saved_prior = st.prior and not summary.get("warm_equals_cold", False)
    if saved_prior:  # the checkpoint holds the prior law, added to the configured network's cold start
        summary["prior"] = True
        summary["network"]["prior"] = True
        prior = PriorLaw.build(
            plant, feats, int(plain["controller"]["neurons"]), theta, float(plain["controller"]["T_c"])
        )
        at_rest = RKNNController(plant, rknn_config(base_plain), batch=1, prior=prior)
    else:
        at_rest = RKNNController(plant, rknn_config(plain), batch=1, theta0=theta)
    # how hard the saved network pulls u toward the nominal model's steady input at rest
    # (docs/pretraining.md, "The nominal model in the weights"): 0 for the cold start and a prior
    summary["rest_gain"] = rest_gain(at_rest).tolist()
    path = save_controller(
        out_dir / "controller.pt",
        theta,
        plant.name,
        feats,
        plant.n_u,
        plain["controller"]["neurons"],
        plain["controller"]["T_c"],
        config={**plain, "pretrain_summary": summary},
        prior=saved_prior,
    )
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=True))
    if writer is not None:
        writer.add_text("summary", "```\n" + json.dumps(summary, indent=2) + "\n```")
        writer.close()
    if not quiet:
        print(format_summary(summary, path))
    return path


def _start_name(best: int, n_fin: int, has_pi: bool) -> str:
    """The fit's start among the candidates [finals…, cold, (pi), (previous)]."""
    if best < n_fin:
        return f"env {best}"
    k = best - n_fin
    names = ["cold", *(["pi"] if has_pi else []), "previous"]
    return names[min(k, len(names) - 1)]


def _log_collect(writer, traj: Trajectory, base: int) -> None:
    """Per-step means over the collecting environments."""
    e = traj.r - traj.y
    a, d = traj.u_nn.abs(), traj.du.abs()
    share = (d / (a + d).clamp_min(torch.finfo(a.dtype).tiny)).mean(-1)  # (B, T)
    for n in range(traj.t.shape[0]):
        writer.add_scalar("collect/objective_F", float(traj.F[:, n].mean()), base + n)
        writer.add_scalar("collect/error_rms", float(e[:, n].pow(2).mean().sqrt()), base + n)
        writer.add_scalar("collect/du_share", float(share[:, n].mean()), base + n)
        writer.add_scalar("collect/lm_mu_median", float(traj.mu[:, n].median()), base + n)
