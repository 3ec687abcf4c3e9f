"""Test helpers: the RK-NN controller in the simulation harness, built the way a user would, and
the command line run as a user runs it."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from rknn_torch.config import RKNNConfig
from rknn_torch.control import RKNNController
from rknn_torch.control.protocol import OPERATIONS
from rknn_torch.scenarios import Case
from rknn_torch.sim import Simulation, Trajectory

ROOT = Path(__file__).resolve().parents[1]


def cli(*args: str, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python scripts/run.py *args`` in the repository root, to its end; output captured as text,
    ``env`` added to this process's environment."""
    return subprocess.run(
        [sys.executable, "scripts/run.py", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def start_cli(*args: str, **popen: Any) -> subprocess.Popen:
    """``python scripts/run.py *args`` started in the repository root (to be signalled while it
    runs); output captured as text, ``popen`` passed on to :class:`subprocess.Popen`."""
    return subprocess.Popen(
        [sys.executable, "scripts/run.py", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **popen,
    )


def wait_until(done: Callable[[], bool], timeout: float) -> None:
    """Poll ``done`` every 50 ms until it holds or ``timeout`` seconds have passed (the caller's
    assertions then say what did not happen)."""
    deadline = time.time() + timeout
    while not done() and time.time() < deadline:
        time.sleep(0.05)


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


def synthetic_trajectory(y, r, u, u_nn, du) -> Trajectory:
    """A :class:`Trajectory` of given ``(B, T, ·)`` outputs, references and inputs (float64, no
    estimated parameters, zero timings), to check metrics against values written by hand."""
    B, T, _ = y.shape
    dt = torch.float64
    z = torch.zeros(B, T, 0, dtype=dt)
    return Trajectory(
        t=torch.arange(T, dtype=dt),
        y=y,
        y_meas=y,
        r=r,
        u=u,
        u_nn=u_nn,
        du=du,
        theta_hat=z,
        theta_true=z,
        F=torch.zeros(B, T, dtype=dt),
        mu=torch.zeros(B, T, dtype=dt),
        theta=torch.zeros(B, T, 1, dtype=dt),
        x=torch.zeros(B, T, 3, dtype=dt),
        x_hat=torch.zeros(B, T, 3, dtype=dt),
        times_ms={k: torch.zeros(T, dtype=dt) for k in (*OPERATIONS, "plant")},
        counters={"nonfinite_steps": torch.zeros(B, dtype=torch.long)},
    )


@functools.cache
def settled_three_tank(rest_du: float = 0.0) -> tuple[Simulation, Trajectory]:
    """The three tanks held at their steady state r = (0.2, 0.15) m for 600 steps, 4 environments
    with random initial output weights (``controller.weight_scale`` = 0.05, W0 ≠ 0 as a warm start)
    and ``lm.stall_patience`` = 20, so the settled loops stall at rest several times; with
    ``lm.stall_rest_du`` = ``rest_du``. ``(loop, trajectory)``, run once per test session and
    shared: read it, do not step it."""
    from rknn_torch.config import ControllerConfig, LMConfig
    from rknn_torch.scenarios import Constant

    lm = LMConfig(stall_patience=20, stall_rest_du=rest_du)
    cfg = RKNNConfig(controller=ControllerConfig(lm=lm, weight_scale=0.05))
    loop = closed_loop("three_tank", Case(), Constant((0.2, 0.15)), cfg, batch=4)
    return loop, loop.run(600)


def spy_pretrain_loops(monkeypatch, spy) -> None:
    """Replace :func:`rknn_torch.app.pretrain.collecting.make_loop` with ``spy`` wherever pretraining
    builds a loop: the collecting loop (:mod:`~rknn_torch.app.pretrain.run`) and the selection's
    (:mod:`~rknn_torch.app.pretrain.select`)."""
    from rknn_torch.app.pretrain import run, select

    for module in (run, select):
        monkeypatch.setattr(module, "make_loop", spy)
