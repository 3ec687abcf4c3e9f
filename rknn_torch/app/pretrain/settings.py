"""The ``pretrain:`` section (:class:`PretrainSettings`), its run lengths and the Hydra schema of
``conf/pretrain.yaml``."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import ListConfig

from ..schema import CommonConfig


@dataclass
class PretrainSettings:
    """The ``pretrain:`` section (:mod:`rknn_torch.app.pretrain` says what each phase does)."""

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
    from ...config import ConfigError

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
