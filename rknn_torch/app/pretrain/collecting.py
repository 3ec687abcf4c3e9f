"""The collecting closed loop (phase 1 of :mod:`rknn_torch.app.pretrain`): the nominal model as the
truth, the pooled samples of the K-step objective it records, and the early-phase metrics."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...config import SimConfig
from ...control import RKNNController
from ...control.objective import PredictionProblem
from ...control.prior import PriorLaw
from ...noise import counter_normal
from ...plants import Plant
from ...sim import PlantSimulator, Simulation, Trajectory
from .references import Scenario


class _FeatureRecorder:
    """Wraps the loop's :class:`FeatureSpec`: records every C[n] it builds (one call per step)."""

    def __init__(self, spec) -> None:
        self.spec = spec
        self.log: list[torch.Tensor] = []

    def __getattr__(self, name: str):
        return getattr(self.spec, name)

    def build(self, *args, **kwargs) -> torch.Tensor:
        c = self.spec.build(*args, **kwargs)
        self.log.append(c.detach().clone())
        return c


def run_cold_start(ctrl: RKNNController, seed: int = 0) -> torch.Tensor:
    """The Θ ``(1, Z)`` a default run (``seed`` 0, environment 0) starts from: W = 0, centres
    around [u0; 0] (the plant's documented steady input), widths σ0 — as the controller draws it."""
    cc, pl, lay = ctrl.config.controller, ctrl.plant, ctrl.network.layout
    normals = counter_normal(
        seed, torch.zeros(1, dtype=torch.long), 0, lay.R * lay.S + lay.S * lay.N, stream=2, dtype=ctrl.dtype
    )
    offset = torch.zeros(ctrl.features.n_features, dtype=ctrl.dtype)
    offset[: pl.n_u] = pl.scale_u(pl.steady_state(1, ctrl.dtype)[1])[0]
    return ctrl.network.init_weights(
        normals, cc.sigma0, cc.center_scale, cc.weight_scale, center_offset=offset
    )


def nominal_model_truth(ctrl: RKNNController, params: torch.Tensor | None = None) -> PlantSimulator:
    """The "true plant" of pretraining: the controller's own RK model with the nominal parameters
    (or ``params (B, n_p)``, the validation's shifted ones: :func:`shifted_params`)."""
    pl = ctrl.model.plant
    return PlantSimulator(
        pl,
        pl.nominal_params(ctrl.batch, ctrl.dtype, ctrl.device) if params is None else params,
        substeps=ctrl.model.substeps,
        tableau=ctrl.model.tableau,
    )


def make_loop(
    plain: dict,
    plant: Plant,
    scenario: Scenario,
    env_ids: torch.Tensor,
    theta0: torch.Tensor | None,
    params: torch.Tensor | None = None,
    known: bool = False,
    prior: PriorLaw | None = None,
) -> Simulation:
    """A closed loop over the scenario's environments with the nominal model as the truth (with
    ``params``, the model with those parameters; ``known``: the controller's θ̂[0] is them too;
    ``prior``: a prior law added to the network's step, :mod:`rknn_torch.control.prior`)."""
    from ..runner import build_case, rknn_config

    case = build_case(plain["case"])
    ctrl = RKNNController(
        plant,
        rknn_config(plain),
        batch=env_ids.shape[0],
        noise_std=tuple(case.noise_std),
        estimate=tuple(case.estimate),
        theta0=theta0,
        prior=prior,
        seed=int(plain["seed"]),
        env_ids=env_ids,
        dtype=plain["dtype"],
        device=plain["device"],
    )
    if known and params is not None:
        ctrl.observer.p_prior = params.to(ctrl.theta)
    x0 = scenario.x0.to(dtype=ctrl.dtype, device=ctrl.device)
    u0 = plant.unscale_u(scenario.u0.to(dtype=ctrl.dtype, device=ctrl.device))
    sim = Simulation(
        ctrl,
        case,
        scenario.reference,
        sim=SimConfig(),
        seed=int(plain["seed"]),
        env_ids=env_ids,
        x0=x0,
        u0=u0,
    )
    sim.sim = nominal_model_truth(ctrl, None if params is None else params.to(ctrl.theta))
    return sim


@dataclass
class Samples:
    """Pooled samples of the K-step objective: one per environment and step."""

    c: torch.Tensor  # (M, N) features
    x: torch.Tensor  # (M, n_x) x̃[n]
    p: torch.Tensor  # (M, n_p) θ̂
    r: torch.Tensor  # (M, K, Q) scaled references of the horizon

    def problem(
        self, ctrl: RKNNController, idx: torch.Tensor | None = None
    ) -> tuple[PredictionProblem, torch.Tensor]:
        c, x, p, r = self.c, self.x, self.p, self.r
        if idx is not None:
            c, x, p, r = c[idx], x[idx], p[idx], r[idx]
        R = ctrl.plant.n_u
        sl = ctrl.sqrt_lam if ctrl.sqrt_lam.dim() == 1 else ctrl.sqrt_lam[:1]
        problem = PredictionProblem(
            ctrl.model, x, p, r, c[:, :R], sl, ctrl.sqrt_bound, ctrl.config.model.derivatives
        )
        return problem, c

    def __len__(self) -> int:
        return self.c.shape[0]


def collect(loop: Simulation, steps: int, progress=None) -> tuple[Trajectory, Samples]:
    """Run the loop and return its trajectory and the pooled objective samples."""
    ctrl = loop.controller
    rec = _FeatureRecorder(ctrl.features)
    ctrl.features = rec
    try:
        r_grid = loop.reference_grid(steps)
        traj = loop.run(steps, progress=progress)
    finally:
        ctrl.features = rec.spec
    if len(rec.log) != steps:
        raise RuntimeError(f"pretrain: recorded {len(rec.log)} feature vectors for {steps} steps")
    c = torch.stack(rec.log, dim=1)  # (B, T, N)
    pl, K = loop.plant, ctrl.config.controller.horizon
    r_s = pl.scale_y(r_grid)
    if ctrl.config.controller.preview:
        r = torch.stack([r_s[:, n + 1 : n + K + 1] for n in range(steps)], dim=1)
    else:
        r = r_s[:, :steps].unsqueeze(2).expand(-1, -1, K, -1)
    B = loop.batch
    p = ctrl.p_hat.unsqueeze(1).expand(B, steps, -1)
    samples = Samples(
        c=c.reshape(B * steps, -1),
        x=traj.x_hat.reshape(B * steps, -1),
        p=p.reshape(B * steps, -1),
        r=r.reshape(B * steps, K, -1),
    )
    return traj, samples


def early_metrics(
    traj: Trajectory, T_s: float, start: int = 0, ise_steps: int | None = None, du_steps: int = 50
) -> dict:
    """Per environment: ISE per output over ``ise_steps`` (default 10 % of the run) from ``start``
    and δu share per input (mean |δu|/(|u_NN| + |δu|)) over ``du_steps`` from ``start``."""
    T = traj.t.shape[0]
    n_ise = ise_steps if ise_steps is not None else max(1, T // 10)
    e = (traj.r - traj.y)[:, start : start + n_ise]
    a = traj.u_nn[:, start : start + du_steps].abs()
    d = traj.du[:, start : start + du_steps].abs()
    share = d / (a + d).clamp_min(torch.finfo(a.dtype).tiny)
    return {"ise": (e * e).sum(1) * T_s, "du_share": share.mean(1)}
