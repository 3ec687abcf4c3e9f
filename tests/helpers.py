"""Test helpers: the RK-NN controller in the simulation harness, built the way a user would."""

from __future__ import annotations

from rknn_torch.config import RKNNConfig
from rknn_torch.control import RKNNController
from rknn_torch.scenarios import Case
from rknn_torch.sim import Simulation


def closed_loop(
    plant,
    case: Case,
    reference,
    config: RKNNConfig | None = None,
    *,
    batch: int = 1,
    seed: int = 0,
    faults=(),
    env_ids=None,
    theta0=None,
    per_env=None,
    sim=None,
    dtype="float64",
) -> Simulation:
    """A :class:`Simulation` of an :class:`RKNNController` told the case's noise and estimated
    parameters (what ``Scenario.controller`` and the Hydra runner do)."""
    ctrl = RKNNController(
        plant,
        config,
        batch=batch,
        noise_std=tuple(case.noise_std),
        estimate=tuple(case.estimate),
        seed=seed,
        env_ids=env_ids,
        theta0=theta0,
        per_env=per_env,
        dtype=dtype,
    )
    return Simulation(ctrl, case, reference, faults=faults, seed=seed, env_ids=env_ids, sim=sim)


def one_sample(problem, m: int):
    """The :class:`~rknn_torch.control.objective.PredictionProblem` of sample (or environment)
    ``m`` alone, as a batch of one: what a reference that works one sample at a time sees."""
    from dataclasses import replace

    return replace(
        problem,
        x=problem.x[m : m + 1],
        p=problem.p[m : m + 1],
        r=problem.r[m : m + 1],
        u_prev=problem.u_prev[m : m + 1],
    )
