"""Structured-config schema of a run, registered in Hydra's ConfigStore.

The dataclasses of :mod:`rknn_torch.config` are reused for the controller, EKF, estimator, model
and simulator — they hold every default, and ``conf/`` only what differs; this module adds the
plant, case, reference and logger groups and the run's root. Registered here (inside the package,
not in a script) so that ``compose()`` in tests finds it. A typo or a wrong type in ``conf/`` or on
the command line fails with the full key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore

from ..config import ControllerConfig, EKFConfig, EstimatorConfig, ModelConfig, SimConfig


@dataclass
class PlantConfig:
    """Which plant, and the paper's per-plant scenario data the case/reference groups use."""

    name: str = "three_tank"
    # a Python module to import first, for a plant registered outside the package (on PYTHONPATH)
    module: str | None = None
    # start at the steady state whose outputs are these (physical, one per output), solved from
    # f(x, u) = 0, g(x) = y with the nominal parameters; None → the plant's documented steady state
    operating_point: list[float] | None = None
    noise_std: list[float] = field(default_factory=list)  # the paper's noise case, per output
    # the paper's uncertain case: {parameter: law}, each law the fields of
    # rknn_torch.scenarios.ParameterLaw (kind sinusoid|step|ramp, offset, amplitude, period, start,
    # duration); untyped here so that a law for any parameter can be added (+case.param_laws.<name>=…)
    uncertain: dict[str, Any] = field(default_factory=dict)
    staircase: dict[str, Any] = field(default_factory=dict)  # {times, levels, steps}
    sinusoid: dict[str, Any] = field(default_factory=dict)  # {offset, amplitude, period, steps}
    constant: dict[str, Any] = field(default_factory=dict)  # {value, steps}
    uncertain_reference: list[float] = field(default_factory=list)  # constant r of uncertain case
    uncertain_estimate: list[str] = field(default_factory=list)  # parameters to estimate
    uncertain_steps: int = 600
    # the network a pretraining with the PI start (pretrain.fit_start=pi) gives this plant's
    # checkpoint: at least this many neurons (None: 2 n_y, one antisymmetric pair per output)
    pretrain_neurons: int | None = None
    # … and the preview errors pe<q>_<k> among its features (pretrain.preview_features=null)
    pretrain_preview: bool = False
    # … and β of the fit's imitation term (pretrain.fit_imitation=null; 0: the K-step loss alone)
    pretrain_imitation: float = 0.0
    # … and s of the collecting loop's parameter draws (pretrain.collect_param_shift=null; 0: the
    # nominal model everywhere)
    pretrain_param_shift: float = 0.0
    # the pretraining's reference hold times [min, max] in steps (pretrain.hold_min / hold_max
    # null), and the length of its collecting and validation runs (pretrain.steps /
    # validate_steps null); None: 40–100 steps, runs of 300 and 240 (pretrain.RUN_LENGTHS)
    pretrain_hold: list[int] | None = None
    pretrain_steps: int | None = None


@dataclass
class CaseConfig:
    name: str = "nominal"
    noise_std: list[float] = field(default_factory=list)
    param_laws: dict[str, Any] = field(default_factory=dict)  # {parameter: ParameterLaw fields}
    estimate: list[str] = field(default_factory=list)


@dataclass
class ReferenceConfig:
    kind: str = "staircase"  # staircase | sinusoid | constant
    times: list[float] = field(default_factory=list)
    levels: list[list[float]] = field(default_factory=list)
    offset: list[float] = field(default_factory=list)
    amplitude: list[float] = field(default_factory=list)
    period: list[float] = field(default_factory=list)
    value: list[float] = field(default_factory=list)
    steps: int = 800


@dataclass
class LoggerConfig:
    tensorboard: bool = True
    figures: bool = True
    log_every: int = 1  # per-step scalars every n steps
    flush_every: int = 50  # write TensorBoard's events to disk every n steps (live view)
    progress: bool = True


@dataclass
class FaultConfig:
    """One scheduled fault (see :mod:`rknn_torch.sim.faults`)."""

    kind: str = "nan"  # nan | inf | frozen | spike | stuck | saturated
    start: int = 0  # first step
    length: int = 1  # steps
    channel: int | None = None  # output (sensor faults) or input (actuator faults) index; None = all
    value: float = 0.0  # spike size / stuck value (physical units) / saturated: ≥ 0 upper, < 0 lower
    envs: list[int] | None = None  # environment ids; None = all


@dataclass
class GridConfig:
    """The vectorised sweep: values per hyperparameter (empty = not swept). Their cartesian product
    is laid over the batch, one environment per grid point, all with the same noise stream, in one
    process (``rknn_torch.control.GRID_KEYS``; ``lam`` applies to every input)."""

    lam: list[float] = field(default_factory=list)
    T_c: list[float] = field(default_factory=list)
    sigma0: list[float] = field(default_factory=list)
    center_scale: list[float] = field(default_factory=list)
    weight_scale: list[float] = field(default_factory=list)
    mu0: list[float] = field(default_factory=list)
    bound_penalty: list[float] = field(default_factory=list)


@dataclass
class CommonConfig:
    """What a run and a pretraining share: plant, case, controller, filters, model, logger, numerics."""

    plant: PlantConfig = field(default_factory=PlantConfig)
    case: CaseConfig = field(default_factory=CaseConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    ekf: EKFConfig = field(default_factory=EKFConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    name: str = "run"
    seed: int = 0
    dtype: str = "float64"
    device: str = "cpu"
    threads: int | None = None  # torch.set_num_threads; None → torch's default


@dataclass
class RunConfig(CommonConfig):
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    steps: int | None = None  # None → reference.steps
    batch: int = 1
    # torch.compile the controller's step and the plant simulation (docs/performance.md)
    compile: bool = False
    # the eager controller step under torch.inference_mode (ControllerBase.inference_mode)
    inference_mode: bool = True
    grid: GridConfig = field(default_factory=GridConfig)
    faults: list[FaultConfig] = field(default_factory=list)  # injected sensor/actuator faults
    checkpoint_every: int = 500  # save the whole loop state every n steps (0 = never)
    resume: str | None = None  # a run directory with checkpoint.pt: continue that run there


def register_configs() -> None:
    """Register the root schema as ``run_schema`` (first entry of ``conf/config.yaml``'s defaults).

    The group files merge into this typed root, so every key anywhere is checked against it.
    """
    ConfigStore.instance().store(name="run_schema", node=RunConfig)


register_configs()
