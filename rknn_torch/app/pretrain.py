"""Offline pretraining of the RK-NN weights Θ on the nominal RK model (a warm start for runs).

``pretrain(cfg, out_dir) -> Path`` (what ``scripts/pretrain.py`` wraps) trains Θ **without the
true plant**: the closed loop's "true plant" is the RK model itself with the nominal parameters,
and every step of the design below uses only the model, the controller and the objective the
runs use. The result is a checkpoint (:mod:`rknn_torch.checkpoint`) that any run or sweep loads
with ``controller.init=<path>``.

Design (three phases; each logged to TensorBoard and shown on the progress bar):

1. **Collect.** The same closed loop as a run (:class:`~rknn_torch.sim.Simulation` of the RK-NN controller: EKF, u⁻,
   K-step prediction, δu, one trust-region LM step per sampling step, u* applied) over
   ``pretrain.batch`` environments for ``pretrain.steps`` steps, with

   - the truth replaced by ``PlantSimulator(model plant, nominal θ, substeps = model.substeps,
     tableau = model.tableau)``: one sampling period of the simulator is then exactly
     :meth:`RKModel.step <rknn_torch.model.RKModel.step>` with the nominal parameters (the
     three-tank smoothed flows ``flow_eps = 1e-4`` included), plus the simulator's physical clamp
     (levels ≥ 0) that never acts inside the operating range. ``sim.*`` of a run plays no part.
   - randomised references: per environment a staircase whose levels are drawn uniformly in the
     plant's operating range — the hull of every reference in ``conf/plant/<plant>.yaml``
     (staircase, sinusoid, constant, uncertain case), widened by ``range_margin``·y_scale — each
     new level within ``max_jump``·y_scale of the previous one (the scenarios' steps are
     0.5–1 y_scale), and kept only where a steady state with inputs inside their bounds exists
     (damped Newton on f(x, u) = 0, g(x) = r, nominal θ). Hold times are uniform in
     [hold_min, hold_max] steps; at a switch only one output changes with probability
     ``single_change``. The run lengths (``steps``, ``validate_steps``, ``hold_min``,
     ``hold_max``) are the plant's where the section leaves them null (:func:`resolve_run_lengths`):
     a fit that never sees a settled level (holds shorter than the plant's slowest open-loop time
     constant, which the summary then notes) has learned transients only — on the three tanks it
     holds y2 worse while y1 steps than a fit of 40–800-step holds in runs of 900, which their
     plant file sets (ISE 2.57× against 1.61× the cold start's).
   - randomised initial states: the steady state of another feasible random level (so an
     environment starts with a set-point step, like the three-tank staircase), the plant's
     documented steady state for a fraction ``nominal_start`` of the environments (where the
     scenarios start) and a reference starting at rest for a fraction ``start_at_rest``.
   - the case's measurement noise if ``case=noise`` (counter-based, per environment, seed 1 by
     default so that pretraining never sees a run's own noise stream).
   - with ``collect_param_shift`` = s > 0 (null: the plant's ``pretrain_param_shift``), the
     uncertain parameters of the plant's ``uncertain:`` section held per environment at a uniform
     draw in centre ± s·half-width of their range (:func:`collected_params`), in the truth and in
     the model alike (the observer's θ̂[0], no estimator), and with the PI start the network's
     ``th_<name>`` features, which read θ̂: a fit of the nominal model alone learns where the
     nominal model's inputs rest, which a drifting plant's do not (measured on the CSTR's
     uncertain case, docs/pretraining.md). The validation stays on the nominal model, and the
     references and initial states are still drawn for it (feasibility and steady states with
     the nominal θ): an environment starts near, not at, its drawn plant's rest.

   Every step records the features C[n] (through a recording wrapper around the loop's
   feature builder — one call per step, checked), x̃[n] and r: one sample of the K-step
   objective per environment and step, exactly the loop's (tests reproduce u⁺ and F from them).

2. **Fit.** One Θ for all samples (a random subsample of ``fit_samples``): Levenberg–Marquardt on
   the pooled K-step loss

       L(Θ) = mean_samples ‖ê_s(f_NN(Θ, C_s))‖²,  ê_s the run's residual (eqs. 5, 71: errors over
                                                  the horizon, √λ Δu and input-bound rows)

   with the structured Jacobian of the runs (J_s = J_m,s G_s, eq. 6), the normal equations
   summed over samples (Z × Z), the relative damping μ·(trace/Z + floor) and Nielsen's
   gain-ratio rule of :mod:`rknn_torch.control.lm`. ``fit_imitation`` = β > 0 adds
   β·mean_s ‖f_NN(Θ, C_s) − u_box,s‖² (:class:`Imitation`: u_box each sample's optimum over the
   input box; measured, no built-in plant is better for it on every aim, docs/pretraining.md), and
   ``fit_rest_hold`` = γ > 0 γ·mean_s ‖f_NN(Θ, C°_s) − u_s[n−1]‖² (:class:`RestHold`: C°_s the
   sample's features at rest at its reference; it weakens the network's pull toward the nominal
   u_ss, which is the nominal K-step optimum's own — measured on the CSTR, it trades the held-out
   staircase for the uncertain case, docs/pretraining.md).
   With ``fit_start=pi`` (the default) the collecting loop starts from the generic PI law
   written into the network
   (:func:`rknn_torch.control.pid_embedding.embed_pi`; the network grows to
   max(S, 2 n_y, ``plant.pretrain_neurons``) neurons and gets the e, Δe features the law needs,
   and with ``preview_features`` — null: the plant's ``pretrain_preview`` — the preview errors
   pe<q>_<k>, k = 1..K, that let it see a set-point change the K-step objective already scores)
   and the fit runs twice, from the enlarged network's cold start and from the PI law; the one
   with the lower loss is the round's result and both are selection candidates. Otherwise it
   starts from the cold start of a default run (``fit_start=cold``) or the best of that and every
   environment's final Θ on the same samples (``fit_start=best``; measured: the final Θs' centres
   drift far out — up to 4.6 scaled units on Van de Vusse — and a warm start from them degraded a
   5000-step noise run).

   Why pool instead of keeping one environment's Θ: the online LM fits Θ to the last few
   samples of its environment, so a final Θ knows its own last set-points (measured: in closed
   loop the final Θs behave like the cold start); and Θ holds RBF centres, so an element-wise
   mean or median across environments mixes unrelated neurons. The pooled fit is one coherent Θ
   that minimises the objective the online LM and δu then work on, so u⁻ = f_NN(Θ, C) starts
   nearer the K-step optimum.

3. **Select** (``validate_batch`` > 0): a closed loop on fresh random staircases (other
   environment ids, the same nominal-model truth) runs the cold start, the unfitted PI start
   (``fit_start=pi``) and each fit with its output weights scaled, W·α for α in
   ``select_scales``, side by side on the same references. A candidate is eligible when its
   early ISE summed over the environments is nowhere above the cold start's (``select_ise_tol``)
   *and* no environment's ISE over the whole validation run, of any output, is above the cold
   start's in that environment by more than ``select_worst_tol`` = 5 % — the issue a user cares
   about is the worst case, and a warm start that helps on average but ruins one staircase is
   not worth loading — and when its early δu share is at least ``select_min_gain`` = 5 % below
   the cold start's. Among the eligible ones the lowest early δu share
   (:func:`validation_fitness`) is saved. The reference row is the cold start of the *configured*
   network, in a loop of its own when the PI start enlarged the network (the enlarged network's
   cold start is then one more candidate). The cold start's own weights and network — those of a
   default run (seed 0, environment 0, :func:`run_cold_start`) — are kept when no candidate beats
   them, so a default run warm-started from such a checkpoint is its cold start, bit for bit,
   rather than something worse, and the summary says so in one line ("warm start = cold start").

   With ``validate_held`` = m > 0 (8 by default) the candidates run once more, on m other random
   staircases that each hold one output (staircase j: output j mod n_y) at its initial level for
   the whole run while the others step, and none may hold that output worse than the cold start
   by more than ``select_worst_tol`` (:func:`held_excess`). The paper's three-tank staircases hold
   y2 while y1 steps; on the selection's other staircases every output moves, so a held output's
   coupling error — tiny beside a stepping output's ISE — is invisible there (measured: the
   three-tank fit the selection keeps without it makes y2's ISE on the paper's staircase 1.6×
   the cold start's, and the fits raise a held output's error here to 3–75 times the cold
   start's; the CSTR's pass, docs/pretraining.md).

   With ``validate_param_shift`` = s > 0 the same candidates run once more on the same staircases
   with the truth's uncertain parameters at centre ± s·half-width of their range in the plant's
   ``uncertain:`` section (for a sinusoid law offset ± s·amplitude; the two ends in alternate
   environments, constant; the plant's estimator on), and must pass the early-ISE and
   worst-environment tests there as well. A fitted network learns where the
   nominal model's inputs rest (its rest gain, :func:`rknn_torch.control.diagnostics.rest_gain`);
   on a plant whose parameters are not the model's, δu then pushes against it on every step. The
   documented range is design knowledge (a robust design would use it too); the law's time course
   is the true plant's and is not used.

``pretrain.rounds`` > 1 repeats 1–2 with the fitted Θ as every environment's start (data from
the warm-started loop, DAgger-style).

Output directory: ``controller.pt`` (Θ as ``(1, Z)``, broadcast by ``load_controller`` to any
batch; plant, feature names, n_u, neurons, T_c, format version and the config with a
``pretrain_summary``), ``summary.json``, TensorBoard event files under ``tb/`` (``collect/*``
per step: mean objective F, RMS error, δu share, median μ; ``fit/*`` per LM iteration: loss, μ,
accepted; ``validate/fitness`` per candidate; the summary as text). ``threads: 1`` by default:
one intra-op thread is faster at these tensor sizes, and far faster on a shared machine
(measured: a 3200-sample rollout 10 ms with one thread, 240 ms with two on a busy 2-core box).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, ListConfig, OmegaConf

from ..checkpoint import load_controller, save_controller
from ..config import SimConfig
from ..control import RKNNController, RKNNNetwork
from ..control.diagnostics import format_gain, rest_gain
from ..control.features import relative_params
from ..control.objective import PredictionProblem, objective, stationary_point
from ..control.prior import PriorLaw
from ..jacobians import batched_jacobian
from ..noise import counter_normal
from ..plants import Plant, make_plant
from ..plants.steady import slowest_time_constant
from ..sim import PlantSimulator, Simulation, Trajectory
from .schema import CommonConfig

# noise streams of the pretraining draws (the loop uses 1: measurement noise, 2: initial Θ)
_STREAM_LEVEL = 11
_STREAM_HOLD = 12
_STREAM_MIX = 13
_STREAM_START = 14
_STREAM_PARAMS = 15
_VALIDATION_ENV_OFFSET = 1_000_000
_HELD_ENV_OFFSET = 2_000_000  # the held-output validation loop's environments (validate_held)


@dataclass
class PretrainSettings:
    """The ``pretrain:`` section (see the module docstring for what each phase does)."""

    batch: int = 128  # environments of the collecting closed loop
    # the run lengths, in steps; None → the plant's (plant.pretrain_steps for both runs,
    # plant.pretrain_hold = [hold_min, hold_max]), else RUN_LENGTHS: 300, 240 and 40–100
    steps: int | None = None  # sampling steps of the collecting closed loop
    hold_min: int | None = None  # reference hold time, steps
    hold_max: int | None = None
    range_margin: float = 0.25  # operating range = scenario hull ± range_margin · y_scale
    r_min: list[float] | None = None  # explicit range per output (physical); None → derived
    r_max: list[float] | None = None
    single_change: float = 0.5  # probability that a switch changes one output only
    max_jump: float = 1.0  # a new level lies within max_jump · y_scale of the previous (0 = anywhere)
    nominal_start: float = 0.25  # fraction of environments starting at the plant's x0
    start_at_rest: float = 0.25  # fraction whose first reference equals the initial level
    u_margin: float = 0.02  # feasible levels need steady inputs in [u_margin, 1 − u_margin] (scaled)
    rounds: int = 1  # collect + fit rounds (> 1: later rounds start from the fitted Θ)
    fit_samples: int = 4096  # random subsample of the pooled samples the fit uses (0 = all)
    fit_iterations: int = 100  # LM iterations on the pooled loss
    fit_mu0: float = 1e-3  # initial relative damping of the pooled LM
    fit_tol: float = 1e-6  # stop after 5 accepted steps in a row with a relative decrease below this
    # the collecting loop's Θ0 and the fit's start: "cold": the default run's cold start | "best":
    # also each environment's final Θ | "pi": the generic PI rule written into the network
    # (rknn_torch/control/pid_embedding.py; the network grows to ≥ 2 n_y neurons and gets the
    # e<q>, de<q> features it needs, and the checkpoint carries them)
    fit_start: str = "pi"
    # with fit_start=pi and controller.preview: also the preview errors pe<q>_<k> = r_q[n+k] − y_q[n],
    # k = 1..K, of every output (rknn_torch/control/features.py), so the network can see a
    # set-point change coming, as the K-step objective does; None → the plant's choice
    # (``pretrain_preview`` in conf/plant/<plant>.yaml: true for the CSTR and the Van de Vusse
    # reactor, docs/pretraining.md)
    preview_features: bool | None = None
    # with fit_start=pi: fit a frozen offset-free prior law instead of the network's weights
    # (rknn_torch/control/prior.py): the PI start's network with every slope relative to the rest
    # features, added to the configured network's cold start, which the online LM adapts as without
    # it. At rest the prior holds u whatever its weights, so it cannot learn the nominal model's pull
    # toward its steady input (docs/pretraining.md, "A prior that holds at rest"). The selection's
    # candidates are the cold start plus each fit with W·α; the checkpoint holds the prior
    prior: bool = False
    # β of the fit's imitation term β·mean ‖u⁻ − u_box‖² (scaled inputs, u_box each sample's K-step
    # optimum over the input box), added to the pooled K-step loss; 0: the K-step loss alone. With
    # β > 0 the fit's losses (summary, TensorBoard fit/loss) include the term.
    # None → the plant's ``pretrain_imitation`` (0 unless conf/plant/<plant>.yaml sets it)
    fit_imitation: float | None = None
    # γ of the fit's rest-hold term γ·mean ‖f_NN(Θ, C°) − u[n−1]‖² (scaled inputs; C° each sample's
    # features at rest at its reference, every error zero: RestHold), added to the pooled loss:
    # asks the network to hold any input at rest, as the cold start and the PI law do, instead of
    # stepping it toward the nominal model's steady input. 0: off (measured: it trades the fit
    # away, docs/pretraining.md, "The nominal model in the weights")
    fit_rest_hold: float = 0.0
    newton_iterations: int = 30  # steady-state solves
    validate_batch: int = 16  # scenarios of the validation / selection loop (0 = keep the fit)
    validate_steps: int | None = None  # the validation runs' length (None: see steps above)
    select_scales: list[float] = field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 1.0])
    select_ise_tol: float = 0.0  # a candidate's early ISE may exceed the cold start's by this fraction
    # … and no environment's ISE over the whole validation run, per output, may exceed the cold
    # start's in the same environment by more than this fraction (the worst case, not the mean)
    select_worst_tol: float = 0.05
    # a candidate must lower the early δu share by at least this fraction of the cold start's: a
    # difference of a few percent on 16 staircases is noise, not a reason to load other weights
    select_min_gain: float = 0.05
    # s > 0: every candidate also runs on the validation staircases with the truth's uncertain
    # parameters (the plant's ``uncertain:`` section) held at centre ± s·half-width of their range
    # (a sinusoid's: offset ± s·amplitude; the ends in alternate environments; shifted_params) and
    # the plant's estimator on, and must pass the early-ISE and worst-environment tests there
    # too — a warm start must not buy its gain with the nominal model. Only the documented range
    # is used, never the law's time course. In [0, 1]; 0: off. > 0 needs validate_batch ≥ 2 (one
    # environment per end) and a plant with uncertain laws and an estimate list.
    validate_param_shift: float = 0.0
    # s > 0: the collecting loop's environments each run a plant whose uncertain parameters (the
    # plant's ``uncertain:`` section) are held at a uniform draw in centre ± s·half-width of their
    # range, known to the controller's model (θ̂ = the truth's, no estimator), so the pooled fit
    # sees one reference with several steady inputs and cannot learn the nominal model's alone
    # (collected_params). In [0, 1]; 0: the nominal model everywhere. None → the plant's
    # ``pretrain_param_shift`` (0 unless conf/plant/<plant>.yaml sets it)
    collect_param_shift: float | None = None
    # staircases of a second validation loop, each holding one output (environment j: output
    # j mod n_y) at its initial level for the whole run while the others step, as the paper's
    # three-tank staircases hold y2 while y1 steps: the held output's whole-run ISE is its coupling
    # error, and no candidate may be worse in it than the cold start by more than
    # select_worst_tol (held_excess) — a veto, like validate_param_shift. 0: off (and no
    # effect with validate_batch = 0, which selects nothing)
    validate_held: int = 8


# The run lengths where neither ``pretrain.*`` nor the plant sets them: a collecting run of 300
# steps, validation runs of 240 (two or three set-point changes), levels held 40–100 steps. A
# plant whose levels settle slowly sets its own (``plant.pretrain_hold``, ``plant.pretrain_steps``):
# the three tanks, whose slowest time constant is about 170 steps (docs/pretraining.md).
RUN_LENGTHS = {"steps": 300, "validate_steps": 240, "hold_min": 40, "hold_max": 100}


def resolve_run_lengths(section: dict, plant_cfg: dict) -> dict:
    """The ``pretrain:`` section with its null run lengths filled in: ``steps`` and
    ``validate_steps`` from ``plant.pretrain_steps``, ``hold_min`` and ``hold_max`` from
    ``plant.pretrain_hold`` ([min, max]), else :data:`RUN_LENGTHS`. A value set in the section
    wins. Raises :class:`ConfigError` for a malformed plant value."""
    from ..config import ConfigError

    hold = plant_cfg.get("pretrain_hold")
    if hold is not None and not (
        isinstance(hold, Sequence | ListConfig)
        and len(hold) == 2
        and all(_is_count(h) for h in hold)
        and 1 <= hold[0] <= hold[1]
    ):
        raise ConfigError(
            f"plant.pretrain_hold: must be null or [min, max] steps, 1 ≤ min ≤ max; got {hold!r}"
        )
    steps = plant_cfg.get("pretrain_steps")
    if steps is not None and not (_is_count(steps) and steps >= 1):
        raise ConfigError(f"plant.pretrain_steps: must be null or ≥ 1 steps, got {steps!r}")
    plant_vals = {
        "steps": steps,
        "validate_steps": steps,
        "hold_min": None if hold is None else hold[0],
        "hold_max": None if hold is None else hold[1],
    }
    out = dict(section)
    for key, default in RUN_LENGTHS.items():
        if out.get(key) is None:
            out[key] = default if plant_vals[key] is None else int(plant_vals[key])
    return out


def _is_count(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def length_source(key: str, section: dict, plant_cfg: dict) -> str:
    """Where run length ``key`` of :func:`resolve_run_lengths` comes from, for error messages:
    ``pretrain.<key>``, the plant's key, or the generic default."""
    if section.get(key) is not None:
        return f"pretrain.{key}"
    plant_key = "pretrain_steps" if key in ("steps", "validate_steps") else "pretrain_hold"
    return f"plant.{plant_key}" if plant_cfg.get(plant_key) is not None else "the default"


def settings_of(plain: dict) -> PretrainSettings:
    """The :class:`PretrainSettings` of a composed pretraining configuration, its run lengths
    resolved (:func:`resolve_run_lengths`)."""
    return PretrainSettings(**resolve_run_lengths(plain["pretrain"], plain["plant"]))


@dataclass
class PretrainConfig(CommonConfig):
    """Root schema of ``conf/pretrain.yaml`` (registered as ``pretrain_schema``)."""

    pretrain: PretrainSettings = field(default_factory=PretrainSettings)
    name: str = "pretrain"
    seed: int = 1  # ≠ the runs' default 0: pretraining never sees a run's own noise stream
    # one intra-op thread: faster at these tensor sizes, and far faster on a busy machine
    threads: int | None = 1


def register_configs() -> None:
    ConfigStore.instance().store(name="pretrain_schema", node=PretrainConfig)


register_configs()


# ---- operating range and steady states ---------------------------------------------------------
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


def _uniform(seed: int, env_ids: torch.Tensor, step: int, dim: int, stream: int) -> torch.Tensor:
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
            cand = lo[idx] + (hi[idx] - lo[idx]) * _uniform(
                self.seed, self.env_ids[idx], k * 64 + t, Q, _STREAM_LEVEL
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
    start = _uniform(seed, env_ids, 0, 2, _STREAM_START)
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
        mix = _uniform(seed, env_ids, k, 2, _STREAM_MIX)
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
            _uniform(seed, env_ids, k, 1, _STREAM_HOLD)[:, 0] * (st.hold_max - st.hold_min + 1)
        ).long().clamp(max=st.hold_max - st.hold_min)
        for b in range(B):
            a = int(n_at[b])
            if a < T:
                ref[b, a : a + int(hold[b])] = new[b]
        n_at += hold
        level = new
        k += 1
    return Scenario(reference=ref, x0=x_init, u0=u_init)


# ---- the collecting closed loop ----------------------------------------------------------------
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


def law_range(law: dict) -> tuple[float, float]:
    """Centre and half-width of a parameter law's documented range (the fields of
    :class:`~rknn_torch.scenarios.cases.ParameterLaw`): offset ± |amplitude| for a sinusoid, the
    span between offset and offset + amplitude for a step or a ramp, whatever its start."""
    from ..scenarios.cases import ParameterLaw

    lw = ParameterLaw(**law)
    if lw.kind == "sinusoid":
        return lw.offset, abs(lw.amplitude)
    return lw.offset + 0.5 * lw.amplitude, 0.5 * abs(lw.amplitude)


def shifted_params(plant: Plant, laws: dict, shift: float, env_ids: torch.Tensor) -> torch.Tensor:
    """The nominal parameters ``(B, n_p)`` with each parameter of ``laws`` (the plant's
    ``uncertain:`` section, {name: law}) held at centre + shift·half-width of its range
    (:func:`law_range`) in the environments of even id and at centre − shift·half-width in the
    others: with shift = 1 both ends of the documented range, constant over the run. Only the
    range is used, not the law's time course."""
    sign = 1.0 - 2.0 * (env_ids % 2).to(torch.float64)
    return _params_in_range(plant, laws, shift, sign[:, None].expand(-1, len(laws)))


def _params_in_range(plant: Plant, laws: dict, shift: float, where: torch.Tensor) -> torch.Tensor:
    """The nominal parameters ``(B, n_p)`` with parameter j of ``laws`` at centre + shift·half-width
    ·where[:, j] of its range (:func:`law_range`); ``where (B, len(laws))`` in [−1, 1]."""
    p = plant.nominal_params(where.shape[0], torch.float64).clone()
    for j, (name, law) in enumerate(laws.items()):
        centre, half = law_range(law)
        p[:, plant.param_names.index(name)] = centre + shift * half * where[:, j]
    return p


def collected_params(
    plant: Plant, laws: dict, shift: float, seed: int, env_ids: torch.Tensor
) -> torch.Tensor:
    """The nominal parameters ``(B, n_p)`` with each parameter of ``laws`` (the plant's
    ``uncertain:`` section) held at centre + shift·half-width·(2U − 1) of its range
    (:func:`law_range`), U uniform in (0, 1), one draw per environment and parameter
    (counter-based: environment i's draw does not depend on B). The collecting loop's truth and
    model with ``collect_param_shift`` = shift."""
    v = _uniform(seed, env_ids, 0, len(laws), _STREAM_PARAMS)
    return _params_in_range(plant, laws, shift, 2.0 * v - 1.0)


def param_features(laws: dict) -> list[str]:
    """``th_<name>`` for every parameter of ``laws`` (the plant's ``uncertain:`` section): the
    features a network trained with ``collect_param_shift`` > 0 reads θ̂ through."""
    return [f"th_{name}" for name in laws]


def _param_note(plant: Plant, plain: dict, shift: float) -> str:
    """The summary's line on a collecting parameter shift: what was drawn, and whether the saved
    network (``plain``'s controller) reads the draws."""
    laws = plain["plant"]["uncertain"]
    have = plain["controller"]["features"] or plant.controller_features()
    reads = [f for f in param_features(laws) if f in have]
    if reads:
        tail = f"the saved network reads them as {', '.join(reads)}"
    else:
        tail = (
            "the saved network reads none of them (the configured network's cold start, or a fit "
            "without th_<name> features: list them in controller.features, or use pretrain.fit_start=pi)"
        )
    return (
        f"collected with the uncertain parameters drawn in centre ± {shift:g}·half-width of their "
        f"range ({', '.join(laws)}), known to the model; {tail}"
    )


def collect_shift(st: PretrainSettings, plant_cfg: dict) -> float:
    """s of the collecting loop's parameter draws: ``pretrain.collect_param_shift``, or the
    plant's ``pretrain_param_shift`` when that is null."""
    s = st.collect_param_shift
    return float(plant_cfg.get("pretrain_param_shift", 0.0) if s is None else s)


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
    from .runner import build_case, rknn_config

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


# ---- the pooled fit ---------------------------------------------------------------------------
@dataclass
class Imitation:
    """The imitation term of the pooled fit, β·mean_s ‖u⁻_s − u_box,s‖² (scaled inputs).

    ``u_box (M, R)``: each sample's optimum of its K-step objective over the input box
    (:func:`~rknn_torch.control.objective.stationary_point` with ``bounded=True``). Why: the K-step
    loss weighs u⁻'s error in the norm of A = J_mᵀJ_m, so a fit may leave u⁻ far from u_box along
    directions where F is flat, and δu ≈ u_box − u⁻ is measured in plain |·| (the δu share); the
    term weighs every direction alike (docs/pretraining.md, "The fit's metric").
    """

    u_box: torch.Tensor
    beta: float

    def penalty(self, u: torch.Tensor) -> torch.Tensor:
        """β·mean_s ‖u_s − u_box,s‖² of the samples' inputs ``u (M, R)``: a scalar."""
        return self.beta * objective(u - self.u_box).mean()


def imitation_beta(st: PretrainSettings, plant_cfg: dict) -> float:
    """β of the fit's imitation term: ``pretrain.fit_imitation``, or the plant's
    ``pretrain_imitation`` when that is null."""
    beta = st.fit_imitation
    return float(plant_cfg.get("pretrain_imitation", 0.0) if beta is None else beta)


def imitation_targets(problem: PredictionProblem, iterations: int = 30) -> torch.Tensor:
    """``u_box (M, R)``: every sample's K-step optimum over the scaled input box, by box-constrained
    Gauss–Newton from the sample's u[n−1] (the residual's own ``u_prev``)."""
    return stationary_point(problem, problem.u_prev, iterations, bounded=True)


@dataclass
class RestHold:
    """The rest-hold term of the pooled fit, γ·mean_s ‖f_NN(Θ, C°_s) − u_s[n−1]‖² (scaled inputs).

    ``c (M, N)``: each sample's features *at rest* — its own u[n−1], the outputs at its reference
    over the whole horizon, every error, difference and preview error zero
    (:func:`rest_features`) — and ``u_prev (M, R)`` that u[n−1]. The term asks the network to hold
    whatever input it has where the loop is at rest, as the cold start (W = 0) and the embedded PI
    law do exactly: its rest gain (:func:`rknn_torch.control.diagnostics.rest_gain`) toward 0.

    Why: on the nominal model a loop at rest at r has u = u_ss(r), so the K-step samples never
    show the network a rest with another input, and a fit extrapolates there — it learns to step
    u toward the nominal model's u_ss (rest gain about −1.6 on the CSTR). A plant whose
    parameters are not the model's rests at another input, and δu then pushes against the
    network on every step (docs/pretraining.md, "The nominal model in the weights"). The rows do
    not contradict a nominal rest (there u[n−1] = u_ss, and holding it is the K-step optimum
    too), but they do contradict the optimum next to it, which steps any other input back to
    u_ss (:func:`~rknn_torch.control.diagnostics.optimum_rest_gain`, −1): measured on the CSTR,
    the term trades the fit's transients for the uncertain case, and it is off by default. The
    paper is silent; it has no pretraining.
    """

    c: torch.Tensor
    u_prev: torch.Tensor
    gamma: float

    def penalty(self, u: torch.Tensor) -> torch.Tensor:
        """γ·mean_s ‖u_s − u_s[n−1]‖² of the network's inputs at the rest features ``u (M, R)``."""
        return self.gamma * objective(u - self.u_prev).mean()


def rest_features(features, plant: Plant, c: torch.Tensor, r: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``C° (M, N)``: the features of each sample ``c (M, N)`` at rest at its reference — u[n−1]
    its own (the first R features), y = r = the horizon's first reference ``r[:, 0] (M, Q)``
    (scaled), e[n] = e[n−1] = e[n−2] = 0, r[n+1..n+K] = r, θ̂ its own ``p (M, n_p)``."""
    return features.at_rest(c[:, : plant.n_u], r[:, 0], relative_params(plant, p))


def pooled_loss(
    controller: RKNNNetwork,
    problem: PredictionProblem,
    c: torch.Tensor,
    theta: torch.Tensor,
    imitation: Imitation | None = None,
    rest: RestHold | None = None,
) -> torch.Tensor:
    """Mean K-step objective (plus the ``imitation`` and ``rest`` terms, if any) of each
    candidate ``theta (C, Z)`` over the samples: ``(C,)``."""
    M = c.shape[0]
    out = []
    for th in theta:
        u = controller.control(th.unsqueeze(0).expand(M, -1), c)
        loss = objective(problem.residual(u)).mean()
        if imitation is not None:
            loss = loss + imitation.penalty(u)
        if rest is not None:
            loss = loss + rest.penalty(
                controller.control(th.unsqueeze(0).expand(rest.c.shape[0], -1), rest.c)
            )
        out.append(loss)
    return torch.stack(out)


def pooled_normal_equations(
    controller: RKNNNetwork,
    problem: PredictionProblem,
    c: torch.Tensor,
    theta: torch.Tensor,
    free: torch.Tensor,
    imitation: Imitation | None = None,
    rest: RestHold | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(L, H (Z, Z), g (Z,))`` of the pooled loss at ``theta (1, Z)``: L as :func:`pooled_loss`,
    H = mean_s G_sᵀ(J_m,sᵀJ_m,s [+ βI])G_s [+ γ mean_s G°_sᵀG°_s] and
    g = mean_s G_sᵀ(J_m,sᵀê_s [+ β(u⁻_s − u_box,s)]) [+ γ mean_s G°_sᵀ(u°_s − u_s[n−1])] — the
    Gauss–Newton half-Hessian and half-gradient in the ``free`` entries of Θ (J_s = J_m,s G_s,
    eq. 6; u°, G° the network's input and its Jacobian at the rest features)."""
    M = c.shape[0]
    u, g = controller.control_jacobian(theta.expand(M, -1), c, problem.derivatives)  # G (eqs. 72–76)
    g = g[..., free]  # (M, R, Z_free)
    e, jm = problem.residual_and_jacobian(u)
    m = jm.transpose(1, 2) @ jm  # (M, R, R)
    gu = (jm.transpose(1, 2) @ e.unsqueeze(-1)).squeeze(-1)  # (M, R)
    loss = objective(e).mean()
    if imitation is not None:
        m = m + imitation.beta * torch.eye(m.shape[-1], dtype=m.dtype, device=m.device)
        gu = gu + imitation.beta * (u - imitation.u_box)
        loss = loss + imitation.penalty(u)
    H = torch.einsum("mrz,mrq,mqy->zy", g, m, g) / M
    grad = torch.einsum("mrz,mr->z", g, gu) / M
    if rest is not None:
        M0 = rest.c.shape[0]
        u0, g0 = controller.control_jacobian(theta.expand(M0, -1), rest.c, problem.derivatives)
        g0 = g0[..., free]
        H = H + rest.gamma * torch.einsum("mrz,mry->zy", g0, g0) / M0
        grad = grad + rest.gamma * torch.einsum("mrz,mr->z", g0, u0 - rest.u_prev) / M0
        loss = loss + rest.penalty(u0)
    return loss, H, grad


@dataclass
class FitResult:
    theta: torch.Tensor  # (1, Z)
    history: list[dict[str, float]]


def pooled_lm(
    controller: RKNNNetwork,
    problem: PredictionProblem,
    c: torch.Tensor,
    theta: torch.Tensor,
    iterations: int,
    mu0: float = 1e-3,
    damping_floor: float = 1e-6,
    tol: float = 1e-6,
    callback=None,
    free: torch.Tensor | None = None,
    patience: int = 5,
    imitation: Imitation | None = None,
    rest: RestHold | None = None,
) -> FitResult:
    """LM on ``L(Θ) = mean_s ‖ê_s(f_NN(Θ, C_s))‖²`` for one ``theta (1, Z)`` (module docstring),
    plus β·mean_s ‖f_NN(Θ, C_s) − u_box,s‖² with an ``imitation`` term and
    γ·mean_s ‖f_NN(Θ, C°_s) − u_s[n−1]‖² with a ``rest`` term (:class:`RestHold`).

    ``free``: indices of the entries of Θ that are fitted (default all); the others stay fixed.
    Stops after ``iterations`` or once ``patience`` accepted steps in a row lowered L by less
    than the fraction ``tol`` (from the cold start, W = 0, the first steps move W alone and
    can be tiny).
    """
    free = torch.arange(theta.shape[-1]) if free is None else free
    Z = free.numel()
    mu, nu = mu0, 2.0
    th = theta.clone()
    history: list[dict[str, float]] = []
    small = 0  # consecutive accepted steps with a relative decrease below tol

    def local(t: torch.Tensor):
        return pooled_normal_equations(controller, problem, c, t, free, imitation, rest)

    f_old, H, grad = local(th)
    eye = torch.eye(Z, dtype=th.dtype, device=th.device)
    for it in range(iterations):
        lam = mu * (torch.trace(H) / Z + damping_floor)
        step = -torch.linalg.solve(H + lam * eye, grad)
        cand = th.clone()
        cand[0, free] += step
        f_new = pooled_loss(controller, problem, c, cand, imitation, rest)[0]
        predicted = -(2.0 * grad @ step + step @ H @ step)
        ratio = float((f_old - f_new) / predicted.clamp_min(1e-300))
        accepted = bool(torch.isfinite(f_new)) and float(predicted) > 0 and ratio > 1e-4
        rel = float((f_old - f_new) / f_old.clamp_min(1e-300)) if accepted else 0.0
        if accepted:
            th = cand
            mu = max(mu * max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3), 1e-10)
            nu = 2.0
            f_old, H, grad = local(th)
        else:
            mu, nu = min(mu * nu, 1e10), min(nu * 2.0, 1e6)
        history.append({"loss": float(f_old), "mu": mu, "accepted": float(accepted), "ratio": ratio})
        if callback is not None:
            callback(it, history[-1])
        small = small + 1 if accepted and rel < tol else (0 if accepted else small)
        if small >= patience:
            break
    return FitResult(theta=th, history=history)


# ---- early-phase metrics ----------------------------------------------------------------------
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


# ---- the entry point --------------------------------------------------------------------------
def _plain(cfg: Any) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    return dict(cfg)


def validate_pretrain(plain: dict) -> None:
    """Check the configuration before any work (the runs' checks plus the ``pretrain`` section)."""
    from ..config import ConfigError
    from .runner import import_plant_module, validate
    from .schema import RunConfig

    base = OmegaConf.to_container(OmegaConf.structured(RunConfig), resolve=True)
    run_like = {**base, **{k: plain[k] for k in ("plant", "case", "controller", "ekf", "estimator", "model")}}
    run_like.update(seed=plain["seed"], dtype=plain["dtype"], device=plain["device"], batch=1)
    import_plant_module(run_like)
    try:  # the reference is not used by pretraining: the plant's steady output stands in for it
        plant = make_plant(plain["plant"]["name"])
        y0 = plant.g(*plant.steady_state(1, torch.float64))[0].tolist()
    except (KeyError, ValueError):  # an unknown plant: validate() names it
        y0 = []
    run_like["reference"] = {**base["reference"], "kind": "constant", "value": y0}
    rule = plain["controller"]["lm"].get("stall_rest_du")
    init = plain["controller"].get("init")  # before validate(), which adopts a prior's into controller.prior
    if init and plain["pretrain"].get("prior"):
        raise ConfigError("pretrain.prior: fits a prior for the cold start; leave controller.init null")
    validate(run_like)
    # validate() adopts a controller.init checkpoint's network into ``plain`` (shared), which the
    # pretraining then loads; not a warm start's stall rule: every pretraining loop — the
    # selection's cold-start reference row among them — keeps a cold start's (null: 0)
    plain["controller"]["lm"]["stall_rest_du"] = rule
    raw = plain["pretrain"]
    st = resolve_run_lengths(raw, plain["plant"])  # the lengths the run will use

    def src(key: str) -> str:  # a run length the section leaves null: say whose value it is
        where = length_source(key, raw, plain["plant"])
        return "" if where == f"pretrain.{key}" else f" (from {where})"

    if plain["case"]["param_laws"] or plain["case"]["estimate"]:
        raise ConfigError("case: pretraining runs on the nominal model; use case=nominal or case=noise")
    if plain["estimator"].get("params") is not None:
        raise ConfigError(
            "estimator.params: pretraining runs on the nominal model and estimates nothing "
            "(pretrain.validate_param_shift runs the plant's estimator where it shifts); leave it null"
        )

    def need(ok: bool, key: str, constraint: str) -> None:
        if not ok:
            got = f"{st[key]!r}{src(key) if key in RUN_LENGTHS else ''}"
            raise ConfigError(f"pretrain.{key}: must be {constraint}, got {got}")

    need(st["batch"] >= 1, "batch", "≥ 1")
    need(st["steps"] >= 1, "steps", "≥ 1")
    need(
        1 <= st["hold_min"] <= st["hold_max"],
        "hold_min",
        f"in [1, hold_max = {st['hold_max']}{src('hold_max')}]",
    )
    need(st["range_margin"] >= 0, "range_margin", "≥ 0")
    need(st["max_jump"] >= 0, "max_jump", "≥ 0 (0 = anywhere in the range)")
    for key in ("single_change", "nominal_start", "start_at_rest"):
        need(0.0 <= st[key] <= 1.0, key, "in [0, 1]")
    need(0.0 <= st["u_margin"] < 0.5, "u_margin", "in [0, 0.5)")
    need(st["rounds"] >= 1, "rounds", "≥ 1")
    need(st["fit_iterations"] >= 0, "fit_iterations", "≥ 0")
    need(st["fit_mu0"] > 0, "fit_mu0", "> 0")
    need(st["fit_start"] in ("cold", "best", "pi"), "fit_start", "'cold', 'best' or 'pi'")
    if st["prior"]:
        need(
            st["fit_start"] == "pi",
            "fit_start",
            "pi with pretrain.prior (the prior is the PI start's network)",
        )
        need(
            st["rounds"] == 1, "rounds", "1 with pretrain.prior (a round collects with the network's weights)"
        )
    if plain["controller"].get("prior"):
        key = "controller.init" if init and plain["controller"]["prior"] == init else "controller.prior"
        raise ConfigError(
            f"{key}: {plain['controller']['prior']} holds a prior law; pretraining collects and selects "
            "without one (pretrain.prior=true fits one): leave it null"
        )
    need(st["fit_samples"] >= 0, "fit_samples", "≥ 0 (0 = all)")
    need(
        st["fit_imitation"] is None or (math.isfinite(st["fit_imitation"]) and st["fit_imitation"] >= 0),
        "fit_imitation",
        "null or a finite β ≥ 0",
    )
    beta = plain["plant"].get("pretrain_imitation", 0.0)
    if not (isinstance(beta, (int, float)) and math.isfinite(beta) and beta >= 0):
        raise ConfigError(f"plant.pretrain_imitation: must be a finite β ≥ 0, got {beta!r}")
    need(math.isfinite(st["fit_rest_hold"]) and st["fit_rest_hold"] >= 0, "fit_rest_hold", "a finite γ ≥ 0")
    need(st["validate_batch"] >= 0, "validate_batch", "≥ 0")
    need(st["validate_steps"] >= 1, "validate_steps", "≥ 1")
    need(
        isinstance(st["validate_held"], int) and st["validate_held"] >= 0,
        "validate_held",
        "a count ≥ 0 (0: no held-output staircases)",
    )
    need(st["select_ise_tol"] >= 0, "select_ise_tol", "≥ 0")
    need(st["select_worst_tol"] >= 0, "select_worst_tol", "≥ 0")
    need(0 <= st["select_min_gain"] < 1, "select_min_gain", "in [0, 1)")
    need(0.0 <= st["validate_param_shift"] <= 1.0, "validate_param_shift", "in [0, 1]")
    need(
        st["collect_param_shift"] is None or 0.0 <= st["collect_param_shift"] <= 1.0,
        "collect_param_shift",
        "null or in [0, 1]",
    )
    plant_shift = plain["plant"].get("pretrain_param_shift", 0.0)
    if not (
        isinstance(plant_shift, (int, float)) and not isinstance(plant_shift, bool) and 0 <= plant_shift <= 1
    ):
        raise ConfigError(f"plant.pretrain_param_shift: must be in [0, 1], got {plant_shift!r}")
    laws = plain["plant"].get("uncertain") or {}
    pname = plain["plant"]["name"]
    if st["collect_param_shift"] is None:
        collect, collect_key = plant_shift, "plant.pretrain_param_shift"
    else:
        collect, collect_key = st["collect_param_shift"], "pretrain.collect_param_shift"
    if collect > 0:
        _check_laws(plant, laws, pname, collect_key)
    if st["validate_param_shift"] > 0:
        _check_laws(plant, laws, pname, "pretrain.validate_param_shift")
        est = plain["plant"].get("uncertain_estimate") or []
        if not est:
            raise ConfigError(
                f"pretrain.validate_param_shift: plant {pname!r} names no parameters to estimate "
                "(plant.uncertain_estimate) where they are shifted"
            )
        need(st["validate_batch"] >= 2, "validate_batch", "≥ 2 with validate_param_shift > 0 (one per end)")
        try:
            plant.check_estimable(est)
        except ValueError as err:
            raise ConfigError(f"plant.uncertain_estimate: {err}") from None
    n_y = plant.n_y  # validate() has refused an unknown plant
    for key in ("r_min", "r_max"):
        need(st[key] is None or len(st[key]) == n_y, key, f"null or {n_y} values")
    if plain["controller"]["horizon"] > 63:
        raise ConfigError("controller.horizon: pretraining supports K ≤ 63")


def _check_laws(plant: Plant, laws: dict, pname: str, key: str) -> None:
    """The plant's ``uncertain:`` section, which ``key`` (a parameter shift) draws from: present,
    naming the plant's parameters, each law with a range."""
    from ..config import ConfigError

    if not laws:
        raise ConfigError(
            f"{key}: plant {pname!r} documents no uncertain parameters (plant.uncertain) to shift"
        )
    for name in laws:
        if name not in plant.param_names:
            raise ConfigError(
                f"{key}: {name!r} (plant.uncertain) is not a parameter of plant {pname!r}: {list(plant.param_names)}"
            )
    for name, law in laws.items():
        try:
            law_range(law)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"plant.uncertain.{name}: {err}") from None


def pretrain(cfg: DictConfig | dict, out_dir: str | Path, quiet: bool = False) -> Path:
    """Pretrain Θ on the nominal model (module docstring); returns the checkpoint's path."""
    plain = _plain(cfg)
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
        from ..control.features import preview_features
        from ..control.pid_embedding import embed_pi, features_for_pi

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
        theta, summary["validation"] = _validate(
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
                from .runner import rknn_config

                theta = run_cold_start(RKNNController(plant, rknn_config(plain), batch=1))
        summary["warm_equals_cold"] = chosen == "cold"
        summary["verdict"] = (
            "no candidate beat the cold start: the checkpoint holds the cold start's weights "
            "(warm start = cold start)"
            if chosen == "cold"
            else f"kept: {chosen}"
        )
    if shift > 0:  # after the selection: the saved network's features
        summary["param_note"] = _param_note(plant, plain, shift)
    wall = time.perf_counter() - wall
    if bar is not None:
        bar.close()
    summary["wall_s"] = wall
    from .runner import rknn_config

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


def _validate(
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
    ids = torch.arange(n) + _VALIDATION_ENV_OFFSET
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
        h_ids = torch.arange(st.validate_held) + _HELD_ENV_OFFSET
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


def format_summary(summary: dict, path: Path) -> str:
    lines = [f"pretrain {summary['plant']}: {summary['wall_s']:.1f} s"]
    if summary.get("network_note"):
        lines.append(f"  {summary['network_note']}")
    if summary.get("hold_note"):
        lines.append(f"  {summary['hold_note']}")
    if summary.get("param_note"):
        lines.append(f"  {summary['param_note']}")
    for i, r in enumerate(summary["rounds"]):
        fits = "; ".join(
            f"from {f['start']} {f['loss_start']:.4g} → {f['loss_final']:.4g} ({f['fit_iterations']} LM iterations)"
            for f in r.get("fits", [r])
        )
        terms = [f"the imitation term β = {r['fit_imitation']:g}"] if r.get("fit_imitation") else []
        terms += [f"the rest-hold term γ = {r['fit_rest_hold']:g}"] if r.get("fit_rest_hold") else []
        term = f", losses with {' and '.join(terms)}" if terms else ""
        lines.append(
            f"  round {i + 1}: {r['samples']} samples (collect {r['collect_s']:.1f} s), fit on {r['fit_samples']} "
            f"(loss cold {r['loss_cold']:.4g}; {fits}; {r['fit_s']:.1f} s{term})"
        )
    v = summary.get("validation")
    if v:
        lines.append(
            "  selection (closed loop on fresh random staircases; early ISE per output, δu share per input):"
        )
        for row in v["candidates"]:
            mark = "*" if row["candidate"] == v["chosen"] else " "
            ise = ", ".join(f"{x:.3g}" for x in row["ise"])
            du = ", ".join(f"{x:.3g}" for x in row["du_share"])
            rat = ", ".join(f"{x:.3f}" for x in row["ise_ratio"])
            worst = row.get("worst_excess", 0.0)
            ok = "" if row["eligible"] else f"  ({row.get('why', 'not better')}: not eligible)"
            shifted = ""
            if "held_excess" in row:
                shifted += f"; held output {100 * row['held_excess']:+.0f} %"
            if "shifted_ise_ratio" in row:
                s_rat = ", ".join(f"{x:.3f}" for x in row["shifted_ise_ratio"])
                shifted += (
                    f"; parameters shifted: ISE ÷ cold [{s_rat}], worst environment "
                    f"{100 * row['shifted_worst_excess']:+.0f} %"
                )
            lines.append(
                f"   {mark} {row['candidate']:<14} δu share ÷ cold {row['fitness']:.3f}, ISE ÷ cold [{rat}], "
                f"worst environment {100 * worst:+.0f} %; ISE [{ise}], δu share [{du}]{shifted}{ok}"
            )
    if summary.get("verdict"):
        lines.append(f"  {summary['verdict']}")
    if summary.get("rest_gain") is not None:
        gain = format_gain(summary["rest_gain"])
        lines.append(
            f"  rest gain {gain}: the network's step per unit of u[n−1] − u_ss at the nominal rest point "
            "(0: offset-free; near −1: it resets u to the model's steady input, which δu fights on a plant "
            "whose parameters differ; see pretrain.validate_param_shift)"
        )
    lines.append(f"  checkpoint: {os.fspath(path)}")
    return "\n".join(lines)


__all__ = [
    "PretrainConfig",
    "PretrainSettings",
    "collect",
    "early_metrics",
    "make_loop",
    "nominal_model_truth",
    "operating_range",
    "pooled_lm",
    "pretrain",
    "random_scenario",
    "resolve_run_lengths",
    "settings_of",
    "steady_states",
]
