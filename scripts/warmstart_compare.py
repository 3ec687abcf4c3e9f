"""Cold against warm start (controller.init=<pretrained checkpoint>), per built-in plant, as Markdown.

python scripts/warmstart_compare.py --threads 1                        # pretrains every plant first
python scripts/warmstart_compare.py --checkpoint cstr=outputs/pretrain/<dir>/controller.pt --plants cstr
python scripts/warmstart_compare.py --batch 64 --out outputs/warmstart/b64.md     # the aims' batch

For each plant (``--plants``; a checkpoint per plant from ``--checkpoint PLANT=PATH``, or a
pretraining with the defaults, ≤ 100 s a plant):

- **its experiments** (``--experiments``; default: the plant's nominal and noise staircase, and
  for the three tanks and the reactor the rest of the paper's eight scenarios, for the CSTR its
  uncertain case), cold and warm side by side: ``--batch`` environments each, environment i of
  the warm half with the same noise stream (environment id i) as environment i of the cold half,
  which is a plain run (the configured network and the weights it draws, no ``controller.init``).
  The warm half takes the checkpoint's network (neurons, features), as ``controller.init`` does;
- **a held-out staircase**: 8 environments of the stress study's draws (``scripts/stress.py``:
  random feasible operating points, three simultaneous multi-output steps, the first at the
  start and rated as change 1, seed 99; ``--heldout-seeds`` for other draws, a row each) — other
  references than the pretraining's and the paper's;
- **other cold starts** (``--cold-seeds S …``): the rows again against the cold start a run of
  seed S draws (its RBF centres; the noise streams stay the run's), one row per seed — a worst
  environment of one cold draw can make a warm start look better or worse than it is
  (``scripts/cold_spread.py``: how far two cold starts differ); ``--experiments`` with no names
  runs the held-out staircase and the notes only;
- **restarts**: a note wherever a warm environment's network restarted (a stall at rest, a
  recovery, a retarget jump: ``RESTARTS``), from which on it goes on from W = 0 — a single
  warm run can lose its weights so (docs/pretraining.md); it counts the warm environments by
  cause and, after a stall with ``controller.lm.stall_rest_du`` = 0, names the option, which keeps
  Θ at a stall at rest; with it on (a warm start's default), a second note counts the stalls at
  rest that kept the weights;
- **one input's fitted law at a time** (``--hold-inputs NAME …``): the checkpoint's output
  weights of those inputs set to 0 (:func:`scale_inputs`), so the warm network holds them at
  u[n−1] as a cold start does and fits the others — which input's fitted slope costs what;
  ``--scale-inputs NAME=FACTOR …`` multiplies them instead (an input's fitted law weakened;
  ``scripts/scale_checkpoint.py`` writes such weights as a checkpoint a run can load);
- **the frozen-network test**: the warm weights with the online LM and δu both off (the network
  alone) on the nominal staircase: steady-state error and whether everything stays finite;
- **the rest gain** (:func:`rknn_torch.control.diagnostics.rest_gain`): how hard the warm network
  pulls u toward the nominal model's steady input at rest, which δu has to push against where
  the plant's parameters are not the model's (the uncertain cases), and the same gain of the
  K-step optimum itself (:func:`~rknn_torch.control.diagnostics.optimum_rest_gain`, near −1: a
  network that imitates the nominal optimum inherits the pull);
- **the zero-δu limit** (``--no-limit`` to skip): the loop every weight set tends to as its δu
  goes to 0, run beside the cold start on each experiment. Weights with δu = 0 put the network's
  u⁻ at the K-step optimum and the LM step leaves it there, so u* is the converged K-step NMPC
  (:mod:`rknn_torch.baselines.nmpc_rk`, monotone Gauss–Newton, ``LIMIT_ITERATIONS`` steps per
  sample; ``tests/test_warmstart_limit.py``). Exact only where the RK-NN loop's objective is the
  NMPC's (no retarget rows, no prediction margin, no terminal rows): not on the Van de Vusse
  reactor, whose row says so.

Reported (worst over the environments): the δu share over the first 20 % of the run counted
only over steps where no input is at a bound (``du_share_early_unsaturated`` of metrics.json),
warm ÷ cold per input; the ISE of every set-point change separately, the largest warm ÷ cold,
twice: per output (``ise_per_stretch``) and of all outputs together in scaled coordinates
(``ise_per_stretch_scaled``: an output held while another steps has a coupling error far below
the stepping output's, whose ratio the first column shows and the second weighs by its size);
the final metrics of metrics.json in two groups, the largest warm ÷ cold of each (with the cold and
the warm value): tracking (ISE, IAE, late RMSE, steady-state error) and the rest (late δu share, parameter
error), apart because a ratio of the cold start's tiny late δu share can hide a worse tracking
metric; and the frozen test. Ratios of quantities that are zero to round-off for the cold start
(below 1e-9) are not formed.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

import rknn_torch.app.pretrain as pt  # noqa: E402
from rknn_torch.app.cli import check_out, describe, emit_markdown, positive_int  # noqa: E402
from rknn_torch.app.compose import compose_config, run_steps  # noqa: E402
from rknn_torch.app.runner import (  # noqa: E402
    ConfigError,
    adopt_init_network,
    build_case,
    build_simulation,
    rknn_config,
    validate,
)
from rknn_torch.baselines import baseline_metrics  # noqa: E402
from rknn_torch.baselines.nmpc_rk import NMPCConfig  # noqa: E402
from rknn_torch.checkpoint import (  # noqa: E402
    input_factors,
    is_prior,
    read_controller,
    scale_input_weights,
    scaled_note,
)
from rknn_torch.config import prediction_margin  # noqa: E402
from rknn_torch.control import RKNNController  # noqa: E402
from rknn_torch.control.diagnostics import format_gain, optimum_rest_gain, rest_gain  # noqa: E402
from rknn_torch.control.objective import bounded_correction, stationary_point  # noqa: E402
from rknn_torch.control.retarget import Retarget  # noqa: E402
from rknn_torch.plants import make_plant  # noqa: E402
from rknn_torch.plants.registry import PLANTS as REGISTERED  # noqa: E402
from rknn_torch.sim import Simulation, Trajectory  # noqa: E402
from rknn_torch.sim.metrics import compute_metrics, flatten_metrics  # noqa: E402
from rknn_torch.sim.trajectory import slice_trajectory  # noqa: E402

ZERO = 1e-9
#: monotone Gauss–Newton steps per sample of the zero-δu limit (measured on the three-tank
#: staircase: 5, 20 and 50 give the same per-change ISE; the plain iteration, monotone=False,
#: cycles there and does not reach the limit)
LIMIT_ITERATIONS = 5
PLANTS = ("three_tank", "van_de_vusse", "cstr")
HELDOUT_BATCH = 8  # environments of the held-out staircase (the stress study's draws)
# the held-out staircase starts with its first (simultaneous) step: its stretch 0 is a change,
# where the paper's staircases start at the run's start (their stretch k ≥ 1 is change k)
HELDOUT_FIRST_CHANGE = 0
EXPERIMENTS = {
    "three_tank": [
        "tts_nominal_staircase",
        "tts_noise_staircase",
        "tts_nominal_sinusoid",
        "tts_uncertain",
    ],
    "van_de_vusse": [
        "vdv_nominal_staircase",
        "vdv_noise_staircase",
        "vdv_nominal_sinusoid",
        "vdv_uncertain",
    ],
    "cstr": ["cstr_nominal_staircase", "cstr_noise_staircase", "cstr_uncertain"],
}
#: the final metrics of metrics.json that measure tracking …
TRACKING = ("/ise/worst", "/iae/worst", "/rmse_late/worst", "/steady_state_rel_error/worst")
#: … and the others: the late δu share and the estimator's parameter error. Two columns, because
#: a ratio of late δu shares (often ~1e-5 for the cold start) can hide a worse tracking metric.
OTHER = ("du_share_late/worst",)


def is_tracking(key: str) -> bool:
    """A flattened metrics.json key of the tracking group (outputs only)."""
    return key.startswith("outputs/") and key.endswith(TRACKING)


def is_other(key: str) -> bool:
    """A flattened metrics.json key of the other group: late δu share, parameter error (worst)."""
    return key.endswith(OTHER) or (key.startswith("params/") and key.endswith("/worst"))


def ratio(c: float, w: float) -> float | None:
    if c is None or w is None or not (math.isfinite(c) and math.isfinite(w)) or abs(c) <= ZERO:
        return None
    return w / c


def _network(plain: dict) -> tuple[int, list[str] | None, str | None]:
    cc = plain["controller"]
    return int(cc["neurons"]), (list(cc["features"]) if cc["features"] else None), cc.get("prior")


def _rest_rule(plain: dict) -> float:
    """``lm.stall_rest_du`` in force (null: 0, a cold start's)."""
    return float(plain["controller"]["lm"].get("stall_rest_du") or 0.0)


def _simulation(plant, plain, case, reference, theta0, ids, x0=None, u0=None) -> Simulation:
    kw = {} if x0 is None else {"x0": x0, "u0": u0}
    ctrl = RKNNController(
        plant,
        rknn_config(plain),
        batch=ids.shape[0],
        noise_std=tuple(case.noise_std),
        estimate=tuple(case.estimate),
        theta0=theta0,
        seed=int(plain["seed"]),
        env_ids=ids,
        **kw,
    )
    return Simulation(ctrl, case, reference, seed=int(plain["seed"]), env_ids=ids, **kw)


def cold_theta(plain: dict, batch: int, seed: int) -> torch.Tensor:
    """The ``(batch, Z)`` cold start a plain run of ``plain`` with ``seed`` draws."""
    cfg = {**plain, "batch": batch, "seed": seed, "controller": {**plain["controller"], "init": None}}
    return build_simulation(cfg)[0].controller.theta.clone()


def scale_inputs(plant, ck: dict, theta: torch.Tensor, factors: dict[str, float]) -> torch.Tensor:
    """``theta (1, Z)``, the network weights of checkpoint ``ck``, with the output weights of each
    input ``name`` of ``factors`` multiplied by ``factors[name]`` (0 holds it at u[n−1]):
    :func:`rknn_torch.checkpoint.scale_input_weights`, its errors named by the options."""
    try:
        return scale_input_weights(plant, ck, theta, factors)
    except ConfigError as err:
        raise ConfigError(f"--hold-inputs/--scale-inputs: {err}") from None


def check_scalable(name: str, checkpoint: str | None, pretrain: dict | None, inputs: list[str]) -> None:
    """Before any work: plant ``name`` has the ``inputs`` to hold or scale, and its warm half is
    a network's weights — not a prior law (``checkpoint``, or the pretraining the comparison would
    run, of configuration ``pretrain``), whose weights are the cold draw's. :class:`ConfigError`
    otherwise, naming the checkpoint or the option."""
    input_indices(make_plant(name), inputs)
    if checkpoint is not None:
        if is_prior(read_controller(checkpoint)):
            raise ConfigError(
                f"--hold-inputs/--scale-inputs: {checkpoint} holds a prior law, not the network's weights"
            )
    elif pretrain is not None and pretrain["pretrain"].get("prior"):
        raise ConfigError(
            "--hold-inputs/--scale-inputs: pretrain.prior=true pretrains a prior law, not the network's weights"
        )


def input_indices(plant, names: list[str]) -> list[int]:
    """The indices of the inputs ``names`` of ``plant``; :class:`ConfigError` for an unknown one."""
    try:
        return plant.input_index(names)
    except ValueError as err:
        raise ConfigError(f"--hold-inputs/--scale-inputs: {err}") from None


def side_by_side(
    plant,
    cold_plain: dict,
    warm_plain: dict,
    case,
    reference,
    warm: torch.Tensor | None,
    B: int,
    x0=None,
    u0=None,
    cold_seed: int | None = None,
):
    """``(cold, warm)`` trajectories of B environments each, the same noise streams (environment
    ids 0…B−1 in both). The cold start is what a plain run of ``cold_plain`` (the configured
    network, no ``controller.init``) draws — with ``cold_seed``, what a run of that seed draws,
    while the noise stays the one of ``warm_plain``'s seed; the warm start runs the checkpoint's
    network (``warm_plain``, adopted) from ``warm``, or — ``warm`` None, a prior law's checkpoint
    (``controller.prior``) — from the same cold draw, with the prior added. One loop of 2B environments when the networks and the rule
    at a stall at rest (``lm.stall_rest_du``: a warm start's default is not a cold one's) agree,
    else two."""
    cold = cold_theta(cold_plain, B, int(cold_plain["seed"] if cold_seed is None else cold_seed))
    warm = cold if warm is None else warm.expand(B, -1).to(cold)
    steps = run_steps(warm_plain)
    per_env = isinstance(reference, torch.Tensor) and reference.dim() == 3  # per-environment references
    if _network(cold_plain) == _network(warm_plain) and _rest_rule(cold_plain) == _rest_rule(warm_plain):
        ids = torch.arange(B).repeat(2)
        two = (x0.repeat(2, 1), u0.repeat(2, 1)) if x0 is not None else (None, None)
        ref = reference.repeat(2, 1, 1) if per_env else reference
        theta0 = torch.cat([cold, warm])
        traj = _simulation(plant, warm_plain, case, ref, theta0, ids, *two).run(steps)
        return slice_trajectory(traj, 0, B), slice_trajectory(traj, B, 2 * B)
    ids = torch.arange(B)
    c = _simulation(plant, cold_plain, case, reference, cold, ids, x0, u0).run(steps)
    w = _simulation(plant, warm_plain, case, reference, warm.clone(), ids, x0, u0)
    return c, w.run(steps)


def compare(
    plant,
    cold: Trajectory,
    warm: Trajectory,
    stretches,
    amps,
    lead: int,
    baseline: bool = False,
    first_change: int = 1,
) -> dict:
    """Warm (or, ``baseline``, a controller without a network: no δu share) against cold.
    ``first_change``: the first stretch that starts at a set-point change (1: the run starts with
    a hold; 0: with a step, :data:`HELDOUT_FIRST_CHANGE`); changes are numbered from 1."""
    mc = compute_metrics(cold, plant, stretches, amps, lead=lead)
    mw = compute_metrics(warm, plant, stretches, amps, lead=lead)
    if baseline:
        baseline_metrics(mw)
    out = {"early": {}, "switch": None, "switch_all": None, "tracking": None, "other": None}
    for sig in plant.inputs:
        c = mc["inputs"][sig.name]["du_share_early_unsaturated"]["worst"]
        w = mw["inputs"][sig.name].get("du_share_early_unsaturated", {}).get("worst", 0.0)
        out["early"][sig.name] = (c, w, ratio(c, w))

    def worst_change(c: dict, w: dict, prefix: str = "") -> tuple[float, str] | None:
        """The largest warm ÷ cold of the worst-environment per-change ISEs ``c``, ``w``."""
        pc, pw = c.get("worst", []), w.get("worst", [])
        worst = None
        for k in range(first_change, len(pc)):  # stretch k starts at change k − first_change + 1
            r = ratio(pc[k], pw[k])
            if r is not None and (worst is None or r > worst[0]):
                worst = (r, f"{prefix}change {k - first_change + 1}")
        return worst

    per_output = [
        worst_change(
            mc["outputs"][sig.name].get("ise_per_stretch", {}),
            mw["outputs"][sig.name].get("ise_per_stretch", {}),
            f"{sig.name}, ",
        )
        for sig in plant.outputs
    ]
    out["switch"] = max((w for w in per_output if w is not None), key=lambda w: w[0], default=None)
    out["switch_all"] = worst_change(
        mc.get("ise_per_stretch_scaled", {}), mw.get("ise_per_stretch_scaled", {})
    )
    fc, fw = flatten_metrics(mc), flatten_metrics(mw)
    out["tracking"] = worst_ratio(fc, fw, is_tracking)
    out["other"] = worst_ratio(fc, fw, is_other)
    return out


#: the events after which an environment's network goes on from W = 0 (RKNNController._restart_where)
RESTARTS = ("lm_resets", "recoveries", "retargets")


def restarted(traj: Trajectory) -> torch.Tensor:
    """``(B,)``: the environments whose network restarted at least once (a stall, a recovery from
    a non-finite prediction or a retarget jump): a warm start gives its weights up there."""
    n = sum(traj.counters[k] for k in RESTARTS if k in traj.counters)
    return torch.as_tensor(n) > 0


#: the causes of a restart, as the note names them
CAUSES = {"lm_resets": "stall", "recoveries": "recovery", "retargets": "retarget"}


def restart_note(label: str, cold: Trajectory, warm: Trajectory) -> str | None:
    """A note when a warm environment's network restarted (None if none did): how many warm and
    cold environments did, the warm ones by cause, and — where a warm network restarted at a stall
    and the run had ``controller.lm.stall_rest_du`` off — the option that keeps Θ at a stall at
    rest."""
    w, c = restarted(warm), restarted(cold)
    if not bool(w.any()):
        return None
    by = {
        name: int((torch.as_tensor(warm.counters[k]) > 0).sum())
        for k, name in CAUSES.items()
        if k in warm.counters
    }
    causes = ", ".join(f"{name} {n}" for name, n in by.items() if n)
    note = (
        f"{label}: the network restarted (stall, recovery or retarget; W = 0 from then on) in "
        f"{int(w.sum())} of {w.numel()} warm ({causes}) and {int(c.sum())} of {c.numel()} cold "
        "environments"
    )
    if by.get("stall") and "lm_rest_stalls" not in warm.counters:
        note += (
            "; `controller.lm.stall_rest_du=1e-6` (a warm start's default, 0 in this run) keeps the weights "
            "where a stall is one at rest"
        )
    return note


def rest_stall_note(label: str, cold: Trajectory, warm: Trajectory) -> str | None:
    """With ``controller.lm.stall_rest_du`` on in the warm half (a warm start's default): a note
    counting the environments where a stall at rest kept the weights (``lm_rest_stalls``), warm
    and — where the cold half ran with the option too — cold; None where the option is off or no
    warm environment had one."""
    if "lm_rest_stalls" not in warm.counters:
        return None
    w = torch.as_tensor(warm.counters["lm_rest_stalls"])
    if not bool((w > 0).any()):
        return None
    note = (
        f"{label}: stalls at rest kept the weights (controller.lm.stall_rest_du) {int(w.sum())} times in "
        f"{int((w > 0).sum())} of {w.numel()} warm environments"
    )
    if "lm_rest_stalls" not in cold.counters:
        return note + "; the cold half restarts at every stall (a cold start's rule, stall_rest_du = 0)"
    c = torch.as_tensor(cold.counters["lm_rest_stalls"])
    return note + f", {int(c.sum())} times in {int((c > 0).sum())} of {c.numel()} cold ones"


def event_notes(label: str, cold: Trajectory, warm: Trajectory) -> list[str]:
    """The notes of one row: :func:`restart_note` and :func:`rest_stall_note`, those that apply."""
    return [n for n in (restart_note(label, cold, warm), rest_stall_note(label, cold, warm)) if n]


def worst_ratio(cold: dict, warm: dict, keep) -> tuple[float, str, float, float] | None:
    """The largest warm ÷ cold over the flattened metrics whose key ``keep`` accepts: (ratio, key,
    cold value, warm value); None if no ratio is formed (a cold value ≤ ``ZERO`` or a missing or
    non-finite one). The values go into the table beside the ratio: a large ratio of a tiny cold
    value (a steady-state error of 1e-9) reads differently from one of a real error."""
    worst = None
    for key, c in cold.items():
        if not keep(key):
            continue
        r = ratio(c, warm.get(key))
        if r is not None and (worst is None or r > worst[0]):
            worst = (r, key, c, warm[key])
    return worst


def limit_is_exact(plant, plain: dict) -> bool:
    """Whether the run's RK-NN objective is the NMPC's: no retarget rows, no prediction margin,
    no terminal rows, δu at u⁻ (the paper's order)."""
    cc = rknn_config(plain).controller
    return (
        not Retarget.available(plant, cc.retarget)
        and prediction_margin(cc, plant) is None
        and cc.terminal_weight == 0
        and cc.correction_order == "paper"
    )


def zero_du_limit(cold_plain: dict, B: int) -> Trajectory:
    """The converged K-step NMPC on the cold half's environments (ids 0…B−1, the same noise)."""
    sim, _, _ = build_simulation(
        {**cold_plain, "batch": B}, "nmpc_rk", NMPCConfig(iterations=LIMIT_ITERATIONS, monotone=True)
    )
    return sim.run(run_steps(cold_plain))


def cold_departure(plant, cold_plain: dict) -> tuple[float, float, int]:
    """On the cold start's nominal staircase (one environment): ``(median, max, n)`` of
    ‖u* − u_opt‖_A ÷ ‖δu‖_A over the n steps where the inputs, the network's u⁻ and the optimum
    u_opt of the step's K-step objective (Gauss–Newton to convergence) all lie inside the bounds.
    1 means the LM step took the whole of δu: the applied input is u_opt + δu."""
    cfg = {**cold_plain, "batch": 1, "controller": {**cold_plain["controller"], "init": None}}
    loop, _, _ = build_simulation(cfg)
    traj, samples = pt.collect(loop, run_steps(cfg))
    ctrl = loop.controller
    problem, c = samples.problem(ctrl)
    theta = torch.cat([traj.theta[0, :1], traj.theta[0, :-1]])  # Θ before each step
    u_minus = ctrl.network.control(theta, c)
    e, jm = problem.residual_and_jacobian(u_minus)
    du = bounded_correction(e, jm, u_minus, ctrl.config.controller.correction_reg)
    u_opt = stationary_point(problem, u_minus)
    _, jm = problem.residual_and_jacobian(u_opt)
    a = jm.transpose(1, 2) @ jm

    def norm(v: torch.Tensor) -> torch.Tensor:
        return (v.unsqueeze(1) @ a @ v.unsqueeze(-1)).reshape(-1).clamp_min(0.0).sqrt()

    u_star = plant.scale_u(traj.u[0])
    inside = [((v > 0) & (v < 1)).all(-1) for v in (u_star, u_minus, u_opt)]
    keep = inside[0] & inside[1] & inside[2] & (norm(du) > 1e-9)
    keep[0] = False  # no Θ before the first step
    if not bool(keep.any()):  # a short run may have no such step
        return math.nan, math.nan, 0
    r = norm(u_star - u_opt)[keep] / norm(du)[keep]
    return float(r.median()), float(r.max()), int(keep.sum())


def frozen(plant, network: dict, warm: torch.Tensor | None, steps: int | None = None) -> tuple[float, bool]:
    """The network alone (online LM, δu and the retarget off) on the plant's nominal staircase:
    worst steady-state error over the outputs, and whether everything stayed finite."""
    cfg = compose_config([f"plant={plant.name}", "case=nominal", "reference=staircase", "logger=none"])
    cfg["controller"] = {**network, "init": None, "correction": False}
    cfg["controller"]["retarget"] = {**network["retarget"], "patience": 0}  # no jump to u_ss either
    # ε = ∞: no LM step, no δu, so no stall (and stall_rest_du, which needs δu, has nothing to do)
    cfg["controller"]["lm"] = {**network["lm"], "epsilon": float("inf"), "stall_rest_du": 0.0}
    _, _, reference = build_simulation(cfg)  # validates
    ctrl = RKNNController(plant, rknn_config(cfg), theta0=warm)
    sim = Simulation(ctrl, build_case(cfg["case"]), reference, seed=int(cfg["seed"]))
    steps = int(steps or cfg["reference"]["steps"])
    traj = sim.run(steps)
    t_grid = torch.arange(steps, dtype=torch.float64) * plant.T_s
    m = compute_metrics(traj, plant, reference.stretches(t_grid), lead=int(cfg["controller"]["horizon"]))
    sse = max(v.get("steady_state_rel_error", {}).get("worst", math.nan) for v in m["outputs"].values())
    ok = bool(torch.isfinite(traj.y).all() and torch.isfinite(traj.u).all())
    return sse, ok


def heldout_case(name: str) -> dict:
    """The case the held-out staircase runs in, whatever the overrides: the nominal one."""
    return compose_config([f"plant={name}", "case=nominal"])["case"]


def heldout(
    plant,
    cold_plain: dict,
    plain: dict,
    warm: torch.Tensor | None,
    seed: int = 99,
    batch: int = HELDOUT_BATCH,
    steps: int | None = None,
    cold_seed: int | None = None,
):
    """The held-out staircase, cold against warm: the two trajectories, the constant stretches
    and the horizon (for :func:`compare` with ``first_change=HELDOUT_FIRST_CHANGE``).
    ``cold_seed``: the cold start a run of that seed draws (:func:`side_by_side`)."""
    import stress  # a sibling script: scripts/ is on the path

    x0, u0, ref, holds, hold, _, _ = stress.scenario(plant, batch, 3, 0.05, 4.0, seed, 100)
    ref = ref[:, hold:]  # the study's first hold is at rest: start with the first (simultaneous) step
    holds = [(a - hold, b - hold) for a, b in holds[1:]]
    if steps:
        ref = ref[:, :steps]
        holds = [(a, min(b, steps)) for a, b in holds if a < steps]
    cfg = {
        **plain,
        "steps": int(ref.shape[1]),
        "case": heldout_case(plant.name),
    }
    cold_cfg = {**cold_plain, "steps": cfg["steps"], "case": cfg["case"]}
    case = build_case(cfg["case"])
    cold, warm_t = side_by_side(plant, cold_cfg, cfg, case, ref, warm, batch, x0, u0, cold_seed)
    return cold, warm_t, holds, int(cfg["controller"]["horizon"])


def limit_row(plant, cold_plain, cold, B, reference, t_grid, amps, exp, against: str = "") -> str:
    """The table row of the zero-δu limit against the cold start ``cold``, for one experiment
    (``against``: which cold start, in the row's label)."""
    label = f"| {plant.name} | `{exp}`: zero-δu limit (K-step NMPC{against}) |"
    if not limit_is_exact(plant, cold_plain):
        return f"{label} – | not the NMPC here (retarget or margin rows) | – | – | – |"
    lim = zero_du_limit(cold_plain, B)
    res = compare(
        plant, cold, lim, reference.stretches(t_grid), amps, int(cold_plain["controller"]["horizon"]), True
    )
    sw, sa, trk, oth = worst_cells(res)
    return f"{label} 0 (δu ≡ 0) | {sw} | {sa} | {trk} | {oth} |"


def worst_cells(res: dict) -> tuple[str, str, str, str]:
    """The table's "worst set-point change" (per output, then all outputs), "worst tracking
    metric" and "worst other final metric" cells of a comparison."""

    def change(w):  # (ratio, which change)
        return "–" if w is None else f"{w[0]:.2f} ({w[1]})"

    def final(w):  # (ratio, metric, cold value, warm value): worst_ratio
        return "–" if w is None else f"{w[0]:.2f} ({w[1]}: {w[2]:.3g} → {w[3]:.3g})"

    return change(res["switch"]), change(res["switch_all"]), final(res["tracking"]), final(res["other"])


def fmt_ratio(r) -> str:
    return "–" if r is None else f"{r:.2f}"


def early_cell(res: dict) -> str:
    """The table's early δu share cell: each input's ratio with its two values."""
    return ", ".join(f"{u} {fmt_ratio(r)} ({c:.3g} → {w:.3g})" for u, (c, w, r) in res["early"].items())


def check_arguments(
    ap: argparse.ArgumentParser,
    plants: list[str],
    experiments: list[str] | None,
    out: Path | None,
    inputs: Iterable[str] = (),
) -> None:
    """Before any work (shared with ``scripts/cold_spread.py``): every plant of ``--plants`` is
    registered, every experiment of ``--experiments`` exists and is of one of them, and ``--out``
    can be written and is none of the ``inputs`` (the checkpoints); ``ap.error`` (status 2) otherwise."""
    from hydra.errors import HydraException

    hint = " (an override? give overrides before the options, or after --)"
    unknown = [name for name in plants if name not in REGISTERED]
    if unknown:
        why = hint if any("=" in name for name in unknown) else ""
        ap.error(f"--plants {unknown}: no such plant; registered: {sorted(REGISTERED)}{why}")
    of = {}
    for exp in experiments or []:
        if "=" in exp:
            ap.error(f"--experiments {exp}: no such experiment{hint}")
        try:
            of[exp] = compose_config([f"experiment={exp}", "logger=none"])["plant"]["name"]
        except HydraException as err:
            ap.error(f"--experiments {exp}: {describe(err)}")
    stray = [e for e, p in of.items() if p not in plants]
    if stray:
        ap.error(f"--experiments {stray}: not of --plants {plants}")
    try:
        check_out(out, inputs)
    except ConfigError as err:
        ap.error(str(err))


def check_runs(
    plants: list[str], experiments: list[str] | None, overrides: list[str], batch: int, heldout: bool = True
) -> None:
    """Before any work (a pretraining included; shared with ``scripts/cold_spread.py``): the cold
    run of every experiment of every plant (``experiments``, default :data:`EXPERIMENTS`; ``batch``
    environments) and, ``heldout``, the held-out staircase's, composed with ``overrides``, pass
    :func:`rknn_torch.app.runner.validate`: a bad override is :class:`ConfigError` or Hydra's
    error (``run_script`` prints either as one line), not a failure after other plants' work."""

    def cold(cfg: dict, **kw) -> dict:  # the configuration cold_theta builds its simulation of
        return {**cfg, **kw, "controller": {**cfg["controller"], "init": None}}

    for name in plants:
        for exp in EXPERIMENTS.get(name, []) if experiments is None else experiments:
            cfg = compose_config([f"experiment={exp}", "logger=none", *overrides])
            if cfg["plant"]["name"] == name:
                validate(cold(cfg, batch=batch))
        if heldout:
            cfg = compose_config([f"plant={name}", "logger=none", *overrides])
            validate(cold(cfg, batch=HELDOUT_BATCH, case=heldout_case(name)))


def parse_checkpoints(ap: argparse.ArgumentParser, given: list[str], plants: list[str]) -> dict[str, str]:
    """``--checkpoint PLANT=PATH …`` as ``{plant: path}``; ``ap.error`` for one not of that form,
    of a plant not in ``plants`` or of a plant given twice (which of the two was meant?)."""
    ckpts: dict[str, str] = {}
    for kv in given:
        name, sep, path = kv.partition("=")
        if not (sep and name and path):
            ap.error(
                f"--checkpoint {kv}: expected PLANT=PATH, e.g. three_tank=outputs/pretrain/<dir>/controller.pt"
            )
        if name not in plants:
            ap.error(f"--checkpoint {kv}: plant {name!r} is not of --plants {plants}")
        if name in ckpts:
            ap.error(f"--checkpoint {kv}: plant {name!r} already has one ({ckpts[name]}); give one per plant")
        ckpts[name] = path
    return ckpts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "overrides", nargs="*", help="Hydra overrides for every experiment (before the options, or after --)"
    )
    ap.add_argument("--plants", nargs="+", default=list(PLANTS))
    ap.add_argument("--checkpoint", action="append", default=[], metavar="PLANT=PATH")
    ap.add_argument(
        "--experiments",
        nargs="*",
        default=None,
        help="default: the plant's (module docstring); none: only the held-out staircase and the notes",
    )
    ap.add_argument("--batch", type=positive_int, default=1, help="environments per start in each experiment")
    ap.add_argument("--out", type=Path, default=None, help="also write the Markdown here")
    ap.add_argument("--threads", type=positive_int, default=1)
    ap.add_argument(
        "--steps", type=positive_int, default=None, help="shorten every run (experiments, held-out, frozen)"
    )
    ap.add_argument("--no-limit", action="store_true", help="skip the zero-δu limit rows")
    ap.add_argument(
        "--heldout-seeds",
        nargs="+",
        type=int,
        default=[99],
        metavar="SEED",
        help="the held-out staircase's draws: one row per seed (default: 99)",
    )
    ap.add_argument(
        "--pretrain",
        nargs="*",
        action="extend",
        default=[],
        metavar="KEY=VALUE",
        help="overrides of the pretraining it runs (repeatable)",
    )
    ap.add_argument(
        "--cold-seeds",
        nargs="+",
        type=int,
        default=None,
        metavar="SEED",
        help="compare with the cold start each seed draws (its centres; the noise stays the run's): "
        "a row per seed (default: the run's own cold start)",
    )
    ap.add_argument(
        "--hold-inputs",
        nargs="+",
        default=[],
        metavar="INPUT",
        help="the checkpoint's output weights of these inputs set to 0: the warm network holds them "
        "as a cold start does and fits the others (which input's fitted law costs what)",
    )
    ap.add_argument(
        "--scale-inputs",
        nargs="+",
        default=[],
        metavar="INPUT=FACTOR",
        help="the checkpoint's output weights of these inputs multiplied by FACTOR (≥ 0; 0 holds it)",
    )
    args = ap.parse_args(argv)
    if args.cold_seeds is not None and len(set(args.cold_seeds)) < len(args.cold_seeds):
        ap.error(f"--cold-seeds: distinct seeds, got {args.cold_seeds}")
    # before any pretraining or comparison: the arguments, the checkpoints' plants, every run's
    # configuration and the pretraining's
    ckpts = parse_checkpoints(ap, args.checkpoint, args.plants)
    if args.pretrain and all(name in ckpts for name in args.plants):  # said, not refused: harmless
        print(
            f"note: --pretrain {' '.join(args.pretrain)} is not used: every plant of --plants has a "
            "--checkpoint",
            file=sys.stderr,
        )
    check_arguments(ap, args.plants, args.experiments, args.out, list(ckpts.values()))
    for name, path in ckpts.items():
        if (of := read_controller(path, key=f"--checkpoint {name}")["plant"]) != name:
            ap.error(f"--checkpoint {name}={path}: a checkpoint of plant {of!r}, not of {name!r}")
    if args.steps is not None:
        args.overrides = [*args.overrides, f"steps={args.steps}"]
    factors = input_factors(args.hold_inputs, args.scale_inputs)
    torch.set_num_threads(args.threads)
    pretrain_cfgs = {  # composed once, checked below (a copy: the check adopts into it), run after
        name: compose_config([f"plant={name}", "logger=none", *args.pretrain], config_name="pretrain")
        for name in args.plants
        if name not in ckpts
    }
    for name in args.plants if factors else ():
        check_scalable(name, ckpts.get(name), pretrain_cfgs.get(name), list(factors))
    check_runs(args.plants, args.experiments, args.overrides, args.batch)
    for cfg in pretrain_cfgs.values():
        pt.validate_pretrain(copy.deepcopy(cfg))
    lines = [
        "| plant | run | early δu share, warm ÷ cold (unsaturated steps, per input) | worst set-point change ISE per output, warm ÷ cold | worst set-point change ISE of all outputs (scaled), warm ÷ cold | worst final tracking metric, warm ÷ cold | worst late δu share or parameter error, warm ÷ cold |",
        "|---|---|---|---|---|---|---|",
    ]
    notes = []
    seeds = [None] if args.cold_seeds is None else args.cold_seeds

    def against(cold_seed: int | None) -> str:
        return "" if cold_seed is None else f", cold start of seed {cold_seed}"

    for name in args.plants:
        plant = make_plant(name)
        if name not in ckpts:
            t0 = time.perf_counter()
            # to the microsecond, as Hydra's run directories: two comparisons started in the same
            # second must not share (and overwrite) a checkpoint
            stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S-%f")
            out = ROOT / "outputs" / "pretrain" / f"{stamp}_{name}"
            ckpts[name] = str(pt.pretrain(pretrain_cfgs[name], out, quiet=True))
            how = f"with {' '.join(args.pretrain)}" if args.pretrain else "with the defaults"
            notes.append(f"{name}: pretrained {how} in {time.perf_counter() - t0:.0f} s")
            print(notes[-1], file=sys.stderr)
        ck = read_controller(ckpts[name])
        summary = (ck.get("config") or {}).get("pretrain_summary") or {}
        if summary.get("verdict"):
            notes.append(f"{name}: {summary['verdict']}")
        if held_note := scaled_note(ck):
            notes.append(f"{name}: the checkpoint holds {held_note}")
        warm = None if is_prior(ck) else ck["theta"][:1]  # a prior's warm half: the cold draw + the prior
        if factors:
            scaled = scale_inputs(plant, ck, warm, factors)
            held = [n for n, f in factors.items() if f == 0]
            if held:
                notes.append(f"{name}: the warm network holds {', '.join(held)} at u[n−1] (output weights 0)")
            times = [f"{n} multiplied by {f:g}" for n, f in factors.items() if f != 0]
            if times:
                notes.append(f"{name}: the warm network's output weights of {', '.join(times)}")
            if torch.equal(scaled, warm):
                notes.append(
                    f"{name}: --hold-inputs/--scale-inputs changed no weight (the checkpoint's output "
                    f"weights of {', '.join(factors)} are 0, or the factors 1): the warm half is the checkpoint's"
                )
            warm = scaled
        exps = EXPERIMENTS.get(name, []) if args.experiments is None else args.experiments
        for exp, cold_seed in ((e, s) for e in exps for s in seeds):
            cold_plain = compose_config([f"experiment={exp}", "logger=none", *args.overrides])
            plain = compose_config(
                [f"experiment={exp}", "logger=none", f"controller.init={ckpts[name]}", *args.overrides]
            )
            if plain["plant"]["name"] != name:
                continue
            adopt_init_network(plain)  # the checkpoint's network for the warm half
            t0 = time.perf_counter()
            reference = build_simulation(
                {**plain, "batch": 1, "controller": {**plain["controller"], "init": None}}
            )[2]
            case = build_case(plain["case"])
            cold, warm_t = side_by_side(
                plant, cold_plain, plain, case, reference, warm, args.batch, cold_seed=cold_seed
            )
            steps = cold.t.shape[0]
            t_grid = torch.arange(steps, dtype=torch.float64) * plant.T_s
            amps = {n: law["amplitude"] for n, law in plain["case"]["param_laws"].items()}
            res = compare(
                plant, cold, warm_t, reference.stretches(t_grid), amps, int(plain["controller"]["horizon"])
            )
            early = early_cell(res)
            cells = " | ".join(worst_cells(res))
            run = f"`{exp}` (B = {args.batch}{against(cold_seed)})"
            lines.append(f"| {name} | {run} | {early} | {cells} |")
            notes += event_notes(f"{name}, {run}", cold, warm_t)
            if not args.no_limit and cold_seed == seeds[0]:  # once, against the first cold start
                lines.append(
                    limit_row(
                        plant, cold_plain, cold, args.batch, reference, t_grid, amps, exp, against(cold_seed)
                    )
                )
            print(f"{exp}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        plain = compose_config(
            [f"plant={name}", "logger=none", f"controller.init={ckpts[name]}", *args.overrides]
        )
        adopt_init_network(plain)
        cold_plain = compose_config([f"plant={name}", "logger=none", *args.overrides])
        for hseed, cold_seed in ((h, s) for h in args.heldout_seeds for s in seeds):
            c, w, holds, lead = heldout(
                plant, cold_plain, plain, warm, seed=hseed, steps=args.steps, cold_seed=cold_seed
            )
            res = compare(plant, c, w, holds, {}, lead, first_change=HELDOUT_FIRST_CHANGE)
            early = early_cell(res)
            cells = " | ".join(worst_cells(res))
            run = f"held-out staircase (stress draws, seed {hseed}, B = {HELDOUT_BATCH}{against(cold_seed)})"
            lines.append(f"| {name} | {run} | {early} | {cells} |")
            notes += event_notes(f"{name}, {run}", c, w)
        if not args.no_limit and limit_is_exact(plant, cold_plain):
            nominal = compose_config(
                [f"plant={name}", "case=nominal", "reference=staircase", "logger=none", *args.overrides]
            )
            med, top, n = cold_departure(plant, nominal)
            notes.append(
                f"{name}: cold start on the nominal staircase, ‖u* − u_opt‖_A ÷ ‖δu‖_A over {n} "
                f"unsaturated steps: median {med:.4f}, max {top:.4f}"
            )
        sse, ok = frozen(plant, plain["controller"], warm, steps=args.steps)
        notes.append(
            f"{name}: frozen network (warm weights, LM and δu off) on the nominal staircase: steady-state "
            f"error {100 * sse:.2f} % (worst output), {'bounded' if ok else 'NOT finite'}"
        )
        warm_ctrl = RKNNController(plant, rknn_config(plain), theta0=warm)
        notes.append(
            f"{name}: rest gain of the warm network (its step per unit of u[n−1] − u_ss at the nominal "
            f"rest point, scaled; 0: offset-free, −1: resets u to the model's u_ss in one step): "
            f"{format_gain(rest_gain(warm_ctrl))} (row: the input stepped, column: the input offset); "
            f"of the K-step optimum δu steps toward: {format_gain(optimum_rest_gain(warm_ctrl))}"
        )
    cmd = "python scripts/warmstart_compare.py " + " ".join(sys.argv[1:] if argv is None else argv)
    md = "\n".join([*lines, "", *[f"- {n}" for n in notes], f"- command: `{cmd.strip()}`"])
    emit_markdown(md, args.out)
    return 0


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)
