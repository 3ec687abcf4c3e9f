"""A run as a plain function: ``run(cfg, out_dir)`` — what ``scripts/run.py`` wraps.

Tests call :func:`run` with a composed config and a temporary directory; nothing here needs
Hydra's CLI or ``HydraConfig`` (the output directory is passed in).

A run directory holds: ``metrics.json``, ``trajectory.pt`` (what report.py rebuilds figures
from), ``controller.pt`` (final weights, a checkpoint), ``figures/*.png``, TensorBoard event
files under ``tb/`` and, when started through Hydra, ``.hydra/``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
import typing
from collections.abc import Mapping
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from omegaconf import DictConfig, OmegaConf

from ..checkpoint import check_not_source, load_controller, read_controller, save_controller, torch_load
from ..config import (
    ConfigError,
    ControllerConfig,
    EKFConfig,
    EstimatorConfig,
    LMConfig,
    ModelConfig,
    RetargetConfig,
    RKNNConfig,
    SimConfig,
    require,
    warm_stall_rest_du,
)
from ..control import GRID_KEYS, OPERATIONS, Controller
from ..estimation.observer import measurement_std
from ..plants import PLANTS, Plant, make_plant
from ..scenarios.cases import Case, ParameterLaw
from ..scenarios.references import Constant, Sinusoid, Staircase, make_reference
from ..sim import Simulation, Trajectory, compute_metrics, flatten_metrics, slice_trajectory
from ..sim.trajectory import RECORDED

if TYPE_CHECKING:
    from .tensorboard import RunLogger


def _plain(cfg: Any) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    if is_dataclass(cfg):
        return asdict(cfg)
    return dict(cfg)


def check_keys(cfg: dict, schema: type | None = None, prefix: str = "") -> None:
    """Raise :class:`ConfigError` for a key the schema does not know (e.g. added with ``+key=…``).

    Hydra's structured config already rejects typos in overrides without ``+``; a ``+``-added key
    would otherwise reach the dataclasses as an unexpected keyword or be silently ignored.
    """

    from .schema import RunConfig

    schema = schema or RunConfig
    hints = typing.get_type_hints(schema)
    names = {f.name for f in dataclasses.fields(schema)}
    for key, value in cfg.items():
        full = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"{full}: unknown key (not in the schema; known: {sorted(names)})")
        sub = hints[key]
        if dataclasses.is_dataclass(sub) and isinstance(value, dict):
            check_keys(value, sub, full + ".")


def rknn_config(cfg: dict) -> RKNNConfig:
    """The controller's settings (controller, EKF, estimator, model) of a plain run config."""
    c = dict(cfg["controller"])
    c["lm"] = LMConfig(**c["lm"])
    c["retarget"] = RetargetConfig(**c["retarget"])
    return RKNNConfig(
        controller=ControllerConfig(**c),
        ekf=EKFConfig(**cfg["ekf"]),
        estimator=EstimatorConfig(**cfg["estimator"]),
        model=ModelConfig(**cfg["model"]),
    )


def build_case(case: dict) -> Case:
    """The :class:`~rknn_torch.scenarios.Case` of a plain ``case`` section."""
    laws = {}
    fields = [f.name for f in dataclasses.fields(ParameterLaw)]
    for n, law in case["param_laws"].items():
        require(
            isinstance(law, Mapping),
            f"case.param_laws.{n}",
            f"a law, a mapping of {fields} (e.g. {{offset: 0.5}} for a constant)",
            law,
        )
        try:
            laws[n] = ParameterLaw(**law)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"case.param_laws.{n}: {err}") from None
    return Case(
        name=case["name"],
        noise_std=tuple(case["noise_std"]),
        param_laws=laws,
        estimate=tuple(case["estimate"]),
    )


def build_reference(ref: dict):
    """The reference object of a plain ``reference`` section; :class:`ConfigError` naming the key."""
    kind = ref["kind"]
    require(
        kind in ("staircase", "sinusoid", "constant"), "reference.kind", "staircase|sinusoid|constant", kind
    )
    try:
        if kind == "staircase":
            return make_reference(kind, times=ref["times"], levels=ref["levels"])
        if kind == "sinusoid":
            return make_reference(
                kind, offset=ref["offset"], amplitude=ref["amplitude"], period=ref["period"]
            )
        return make_reference(kind, value=ref["value"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"reference: {err}") from None


def operating_point(cfg: dict, plant: Plant) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``plant.operating_point`` solved to a steady state ``(x0 (n_x,), u0 (n_u,))`` (physical), or
    ``(None, None)`` for the plant's documented one; :class:`ConfigError` when there is none."""
    op = cfg["plant"].get("operating_point")
    if op is None:
        return None, None
    from ..plants.steady import operating_point as solve

    require(len(op) == plant.n_y, "plant.operating_point", f"{plant.n_y} values (one per output)", op)
    try:
        x, u = solve(plant, torch.tensor([float(v) for v in op], dtype=torch.float64))
    except ValueError as err:
        raise ConfigError(f"plant.operating_point: {err}") from None
    return x[0], u[0]


def import_plant_module(cfg: dict) -> None:
    """Import ``plant.module`` (a plant registered outside the package); :class:`ConfigError` if it
    cannot be imported."""
    import importlib

    module = cfg["plant"].get("module")
    if not module:
        return
    try:
        importlib.import_module(module)
    except ImportError as err:
        raise ConfigError(
            f"plant.module: cannot import {module!r} ({err}); put the directory that holds it on PYTHONPATH"
        ) from None


def check_device(device: str) -> None:
    """``cpu`` or an existing ``cuda[:i]``; :class:`ConfigError` saying what to use otherwise."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"device: must be 'cpu' or 'cuda' (or 'cuda:<i>'), got {device!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                f"device: {device!r} asked for, but this torch build or machine has no CUDA device "
                "(torch.cuda.is_available() is False); use device=cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device: {device!r}, but only {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type != "cpu":
        raise ConfigError(f"device: must be 'cpu' or 'cuda', got {device!r}")


def _numbers(key: str, values, nested: bool = False) -> list:
    """``values`` as floats (lists of floats for ``nested``); :class:`ConfigError` naming ``key`` for
    anything non-numeric or non-finite."""
    out = []
    for v in values:
        if nested:
            out.append(_numbers(key, v))
            continue
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        require(ok, key, "finite numbers", list(values))
        out.append(float(v))
    return out


def reference_setpoints(ref: dict) -> list[list[float]]:
    """The constant set-points a reference asks for (physical): each stretch of a staircase, the
    constant, the extremes of a sinusoid (every combination of each output's min and max)."""
    import itertools

    kind = ref["kind"]
    if kind == "staircase":
        levels = ref["levels"]
        return [[lv[i] if len(lv) > 1 else lv[0] for lv in levels] for i in range(len(ref["times"]))]
    if kind == "constant":
        return [list(ref["value"])]
    ext = [(o - abs(a), o + abs(a)) for o, a in zip(ref["offset"], ref["amplitude"], strict=False)]
    return [list(c) for c in itertools.product(*ext)]


def check_reference(ref: dict, plant: Plant) -> None:
    """Finite numbers of the right length, and set-points inside the physical bounds of the states
    the outputs measure (a level below 0 m cannot be held); :class:`ConfigError` naming the key."""
    kind = ref["kind"]
    fields = {
        "staircase": ("times", "levels"),
        "sinusoid": ("offset", "amplitude", "period"),
        "constant": ("value",),
    }
    for f in fields.get(kind, ()):
        _numbers(f"reference.{f}", ref[f], nested=f == "levels")
        if f != "times":
            n = len(ref[f])
            require(n == plant.n_y, f"reference.{f}", f"{plant.n_y} entries (one per output)", ref[f])
    if kind == "staircase":
        n_t = len(ref["times"])
        for q, lv in enumerate(ref["levels"]):
            require(
                len(lv) in (1, n_t),
                f"reference.levels[{q}]",
                f"one level per time ({n_t}, as reference.times) or a single level",
                lv,
            )
    if kind == "sinusoid":
        require(all(v > 0 for v in ref["period"]), "reference.period", "> 0 per output", ref["period"])
    if plant.output_states is None:
        return
    for sp in reference_setpoints(ref):
        for q, v in enumerate(sp):
            i = plant.output_states[q]
            lo, hi = plant.x_min[i], plant.x_max[i]
            sig = plant.outputs[q]
            require(
                (lo is None or v >= lo) and (hi is None or v <= hi),
                f"reference ({kind})",
                f"within the physical range of {sig.name} [{lo if lo is not None else '−∞'}, "
                f"{hi if hi is not None else '∞'}] {sig.unit}",
                v,
            )


def reference_warnings(ref: dict, plant: Plant) -> list[str]:
    """One line per set-point of the reference with no steady state whose inputs are inside their
    bounds (nominal parameters): the outputs cannot settle there; the run goes on."""
    from ..plants.steady import solve_steady_state

    if plant.n_u != plant.n_y:
        return []
    pts = reference_setpoints(ref)
    ss = solve_steady_state(plant, torch.tensor(pts, dtype=torch.float64))
    out = []
    for k in (~(ss.ok & ss.inside)).nonzero().flatten().tolist():
        sp = ", ".join(f"{s.name} = {v:g} {s.unit}" for s, v in zip(plant.outputs, pts[k], strict=True))
        if bool(ss.ok[k]):
            need = ", ".join(
                f"{s.name} = {v:.4g} {s.unit} (bounds [{lo:g}, {hi:g}])"
                for s, v, lo, hi in zip(plant.inputs, ss.u[k].tolist(), plant.u_min, plant.u_max, strict=True)
            )
            out.append(f"reference: the set-point ({sp}) needs inputs outside their bounds: {need}")
        else:
            out.append(f"reference: no steady state of {plant.name} found for the set-point ({sp})")
    return out


def adopt_init_network(cfg: dict) -> list[str]:
    """With ``controller.init``: the run takes the checkpoint's network — its neurons S and its
    features Ω (a pretraining may choose them per plant) — in place of ``controller.neurons`` and
    ``controller.features`` (``cfg`` is changed). Returns the lines that say so, and
    "warm start = cold start" when the checkpoint's pretraining kept the cold start's weights,
    and what :func:`~rknn_torch.checkpoint.scale_checkpoint` changed in a checkpoint it wrote.
    A checkpoint of a prior law (:mod:`rknn_torch.control.prior`) is not a network: it becomes
    ``controller.prior``, ``controller.init`` null, the configured network (a line says so).
    Otherwise the weights are a fit, and a null ``lm.stall_rest_du`` becomes
    :func:`~rknn_torch.config.warm_stall_rest_du`'s value, so that a stall at rest keeps them
    (said in a line); with the option set to 0, a line says that a stall at rest gives them up."""
    init = cfg["controller"].get("init")
    if not init:
        return []
    from ..checkpoint import is_prior, scaled_note, warm_equals_cold

    ck = read_controller(init)
    cc = cfg["controller"]
    lines = []
    if is_prior(ck):  # a frozen prior law: added to the configured network, which starts cold
        if ck["plant"] != cfg["plant"]["name"]:
            raise ConfigError(
                f"controller.init: checkpoint {init} does not fit this run: plant {ck['plant']!r} ≠ "
                f"{cfg['plant']['name']!r}"
            )
        if cc.get("prior") and cc["prior"] != init:
            raise ConfigError(
                f"controller.init: {init} holds a prior law, and controller.prior = {cc['prior']} names "
                "another: set one of them"
            )
        cc["prior"], cc["init"] = init, None
        return [  # one line; the prior's network is its own, the configured one stays
            f"controller.init: {init} holds a frozen offset-free prior law (neurons {ck['neurons']}, "
            f"features {list(ck['features'])}): the configured network starts cold and the prior's "
            "step is added to it (controller.prior; docs/pretraining.md, 'A prior that holds at rest')"
        ]
    plant = cfg["plant"]["name"]
    if ck["plant"] == plant and plant in PLANTS:  # another plant's checkpoint: load_controller names it
        own = list(cc["features"] or make_plant(plant).controller_features())
        if ck["neurons"] != cc["neurons"] or list(ck["features"]) != own:
            lines.append(
                f"controller.init: the checkpoint's network replaces the configured one: neurons "
                f"{cc['neurons']} → {ck['neurons']}, features {own} → {list(ck['features'])}"
            )
            cc["neurons"], cc["features"] = int(ck["neurons"]), list(ck["features"])
    if ck.get("with_prior") is not None and ck["plant"] == plant:  # weights adapted with a prior
        if not ck["with_prior"]:
            raise ConfigError(
                f"controller.init: {init} holds weights adapted with a prior law given in Python, which "
                "the checkpoint does not hold: save the prior and set controller.prior"
            )
        if not cc.get("prior"):
            cc["prior"] = ck["with_prior"]
            lines.append(
                f"controller.init: {init}'s weights were adapted with the prior law {ck['with_prior']} "
                "added, and so is it here (controller.prior)"
            )
    scaled = scaled_note(ck) if ck["plant"] == plant else None
    if scaled:
        lines.append(f"controller.init: {init} holds {scaled} (scripts/scale_checkpoint.py)")
    if warm_equals_cold(ck):
        lines.append(
            f"controller.init: warm start = cold start ({init}: its pretraining found no weights "
            "better than the cold start's)"
        )
    elif ck["plant"] == plant:
        lm = cc["lm"]
        if lm.get("stall_rest_du") is None:
            lm["stall_rest_du"] = warm_stall_rest_du(
                None, int(lm.get("stall_patience", 1)), bool(cc.get("correction", True))
            )
            if lm["stall_rest_du"] > 0:
                lines.append(
                    f"controller.init: a stall at rest keeps the fitted weights (controller.lm.stall_rest_du"
                    f" = {lm['stall_rest_du']:g}, a warm start's default; 0 restarts the network there with "
                    "W = 0, as a cold start does: docs/pretraining.md, 'A restart at rest')"
                )
        elif lm["stall_rest_du"] == 0 and cc.get("correction", True) and lm.get("stall_patience", 1) > 0:
            lines.append(
                "controller.init: a stall at rest restarts the network with W = 0, which gives the "
                "fitted weights up (controller.lm.stall_rest_du = 0; null keeps them: "
                "docs/pretraining.md, 'A restart at rest')"
            )
    return lines


def validate(cfg: dict, *, init_batch: bool = True) -> None:
    """Check every key and range constraint before any work starts (raises :class:`ConfigError`).
    ``init_batch``: ``controller.init``'s weights must fit the run's ``batch`` (as the run loads
    them); False for a caller that loads them for another batch."""
    check_keys(cfg)
    import_plant_module(cfg)
    adopt_init_network(cfg)
    pname = cfg["plant"]["name"]
    require(pname in PLANTS, "plant.name", f"one of {sorted(PLANTS)}", pname)
    plant = make_plant(pname)
    rknn_config(cfg).validate(plant)
    SimConfig(**cfg["sim"]).validate()
    case = cfg["case"]
    ns = case["noise_std"]
    require(all(s >= 0 for s in ns), "case.noise_std", "≥ 0 (no negative noise)", ns)
    require(len(ns) in (0, plant.n_y), "case.noise_std", f"empty or {plant.n_y} values", ns)
    for name in case["param_laws"]:
        require(
            name in plant.param_names, f"case.param_laws.{name}", f"one of {list(plant.param_names)}", name
        )
    build_case(case)
    ec = cfg["ekf"]
    if ec["r_std"] is None:  # the observer's R: the case's noise, floored (it must be positive definite)
        require(
            bool((measurement_std(None, ec["r_floor"], ns, plant.y_scale) > 0).all()),
            "ekf.r_floor",
            "> 0 where an output has no measurement noise (R = 0 is not positive definite)",
            ec["r_floor"],
        )
    est = case["estimate"]
    require(len(set(est)) == len(est), "case.estimate", "distinct parameter names", list(est))
    if cfg["estimator"]["params"] is None:
        for name in case["estimate"]:
            require(
                name in plant.estimable,
                "case.estimate",
                f"an estimable parameter of {pname} {list(plant.estimable)} (unknown parameter name)",
                name,
            )
    check_reference(cfg["reference"], plant)
    build_reference(cfg["reference"])
    steps = cfg["steps"] if cfg["steps"] is not None else cfg["reference"]["steps"]
    require(steps >= 1, "steps", "≥ 1", steps)
    require(cfg["batch"] >= 1, "batch", "≥ 1", cfg["batch"])
    require(cfg.get("checkpoint_every", 0) >= 0, "checkpoint_every", "≥ 0", cfg.get("checkpoint_every"))
    grid = active_grid(cfg)
    for k, vals in grid.items():
        require(
            k in GRID_KEYS, f"grid.{k}", f"one of {list(GRID_KEYS)} (a per-environment hyperparameter)", k
        )
        require(len(vals) >= 1, f"grid.{k}", "a non-empty list", vals)
        if k in ("sigma0",):
            require(all(v > 1e-3 for v in vals), f"grid.{k}", "> σ_min = 1e-3", vals)
        elif k in ("T_c", "mu0"):
            require(all(v > 0 for v in vals), f"grid.{k}", "> 0", vals)
        else:
            require(all(v >= 0 for v in vals), f"grid.{k}", "≥ 0", vals)
    if grid:
        require(
            cfg["batch"] == 1,
            "batch",
            "1 when a grid is given (one environment per grid point)",
            cfg["batch"],
        )
    from ..sim.faults import ACTUATOR_FAULTS, Fault

    B, env_ids, _ = batch_and_envs(cfg)  # a grid's environments all have id 0 (one noise stream)
    ids = sorted(set(env_ids.tolist())) if env_ids is not None else list(range(B))
    for i, f in enumerate(cfg.get("faults") or []):
        try:
            fault = Fault(**f)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"faults[{i}]: {err}") from None
        width, what = (plant.n_u, "input") if fault.kind in ACTUATOR_FAULTS else (plant.n_y, "output")
        require(
            fault.fits(width),
            f"faults[{i}].channel",
            f"an {what} index in [0, {width - 1}] (kind {fault.kind})",
            fault.channel,
        )
        if fault.envs is not None:
            has = f"a grid run's, every point: {ids}" if env_ids is not None else f"[0, {B - 1}]"
            require(
                all(e in ids for e in fault.envs),
                f"faults[{i}].envs",
                f"environment ids of the run ({has})",
                list(fault.envs),
            )
    require(cfg["logger"]["log_every"] >= 1, "logger.log_every", "≥ 1", cfg["logger"]["log_every"])
    flush = cfg["logger"].get("flush_every")
    require(flush is None or flush >= 1, "logger.flush_every", "≥ 1", flush)
    threads = cfg.get("threads")
    require(threads is None or threads >= 1, "threads", "≥ 1, or null for torch's default", threads)
    require(cfg["dtype"] in ("float64", "float32"), "dtype", "'float64' or 'float32'", cfg["dtype"])
    check_device(cfg["device"])
    operating_point(cfg, plant)
    init = cfg["controller"].get("init")
    if init:  # the warm start exists and fits (load_controller names what differs)
        feats = tuple(cfg["controller"]["features"] or plant.controller_features())
        # the run's batch too (a grid's: one environment per point), unless the caller checks
        # its own (a pretraining's, validate_pretrain)
        batch = batch_and_envs(cfg)[0] if init_batch else None
        load_controller(init, plant.name, feats, cfg["controller"]["neurons"], batch)
    prior = cfg["controller"].get("prior")
    if prior:  # the prior law's checkpoint exists, is one, is of this plant, and fits the horizon
        from ..control.prior import PriorLaw

        law = PriorLaw.from_checkpoint(prior, plant, 1, torch.float64, "cpu")
        try:
            law.check_horizon(int(cfg["controller"]["horizon"]))
        except ValueError as err:
            raise ConfigError(f"controller.prior: {err}") from None


def check_before_run(cfg: dict) -> None:
    """What :func:`run` checks before its first step: the configuration, or for ``resume=`` the
    checkpoint and the configuration saved in it."""
    plain = _plain(cfg)
    if plain.get("resume"):
        validate(load_checkpoint(plain["resume"])["config"])
    else:
        validate(plain)


def check_own_sources(cfg: dict, out_dir: str | Path) -> None:
    """A run writes ``<out_dir>/controller.pt``: never over the weights it starts from
    (``controller.init``, ``controller.prior``); :class:`ConfigError` before anything is written."""
    cc = _plain(cfg)["controller"]
    check_not_source(
        Path(out_dir) / "controller.pt",
        {"controller.init": cc.get("init"), "controller.prior": cc.get("prior")},
        "the run",
    )


def active_grid(cfg: dict) -> dict[str, list[float]]:
    """The swept hyperparameters of ``cfg["grid"]`` (those with a non-empty list)."""
    return {k: list(v) for k, v in (cfg.get("grid") or {}).items() if v}


def grid_points(grid: dict[str, list[float]]) -> list[dict[str, float]]:
    """The cartesian product of a grid, in row-major order of its keys."""
    import itertools

    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(grid[k] for k in keys))]


def batch_and_envs(cfg: dict) -> tuple[int, torch.Tensor | None, dict[str, torch.Tensor] | None]:
    """``(B, env_ids, per_env)``: with ``cfg["grid"]`` one environment per grid point, every one with
    environment id 0 (so each sees exactly the noise a separate run with the same seed sees)."""
    grid = active_grid(cfg)
    if not grid:
        return int(cfg["batch"]), None, None
    points = grid_points(grid)
    per_env = {k: torch.tensor([p[k] for p in points], dtype=torch.float64) for k in grid}
    return len(points), torch.zeros(len(points), dtype=torch.long), per_env


def build_simulation(
    cfg: dict, controller: str = "rknn", settings: Any = None
) -> tuple[Simulation, Plant, Any]:
    """Validate a plain (resolved) run config and build ``(simulation, plant, reference)`` with the
    named controller (:func:`rknn_torch.app.factory.build_controller`)."""
    from .factory import build_controller

    validate(cfg)
    plant = make_plant(cfg["plant"]["name"])
    reference = build_reference(cfg["reference"])
    case = build_case(cfg["case"])
    x0, u0 = operating_point(cfg, plant)
    _, env_ids, _ = batch_and_envs(cfg)
    ctrl: Controller = build_controller(controller, cfg, plant, settings=settings, x0=x0, u0=u0)
    sim = Simulation(
        ctrl,
        case,
        reference,
        sim=SimConfig(**cfg["sim"]),
        faults=[dict(f) for f in cfg.get("faults") or []],
        seed=int(cfg["seed"]),
        env_ids=env_ids,
    )
    if hasattr(ctrl, "inference_mode"):  # a controller of the ControllerBase family
        ctrl.inference_mode = bool(cfg.get("inference_mode", True))
    if cfg.get("compile"):  # the controller's step and the simulated plant's sampling period
        if not getattr(ctrl, "compilable", False):
            why = getattr(ctrl, "not_compilable_because", "") or "it has no compile()"
            raise ConfigError(
                f"compile: the {controller!r} controller cannot be compiled ({why}); use compile=false"
            )
        ctrl.compile()
        sim.sim.compile()
    return sim, plant, reference


def trajectory_payload(traj: Trajectory, plant: Plant) -> dict:
    """What a run saves for report.py: the trajectory tensors and the plant's signal metadata."""
    data = {k: getattr(traj, k) for k in ("t", *RECORDED)}
    data["times_ms"] = traj.times_ms
    data["counters"] = traj.counters
    meta = {
        "plant": plant.name,
        "time_unit": plant.time_unit,
        "T_s": plant.T_s,
        "outputs": [(s.name, s.unit) for s in plant.outputs],
        "inputs": [(s.name, s.unit) for s in plant.inputs],
        "u_bounds": [(float(lo), float(hi)) for lo, hi in zip(plant.u_min, plant.u_max, strict=True)],
        "params": [(s.name, s.unit) for s in plant.params],
        "estimated": list(traj.estimated),
    }
    return {"traj": data, "meta": meta}


def _check_writable(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".write_test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        raise PermissionError(f"output directory {out_dir} is not writable: {err}") from None


CHECKPOINT_VERSION = 3
"""3: the state is the simulation's (true plant, last input and reading) with the controller's
own inside it (observer, weights, LM); older checkpoints cannot be resumed exactly and are refused."""


def save_checkpoint(path: Path, plain: dict, sim: Simulation, traj: Trajectory, wall: float) -> None:
    """Write the whole simulation state and the trajectory so far, atomically (a kill leaves the old one)."""
    data = {
        "format_version": CHECKPOINT_VERSION,
        "config": plain,
        "state": sim.state_dict(),
        "traj": {f.name: getattr(traj, f.name) for f in dataclasses.fields(Trajectory)},
        "wall_s": wall,
    }
    tmp = path.with_suffix(".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)


def load_checkpoint(run_dir: str | Path) -> dict:
    """Read ``<run_dir>/checkpoint.pt``; clear errors for a missing, unreadable or foreign file."""
    if Path(run_dir).is_file():
        raise ConfigError(f"resume: takes a run's directory, and {run_dir} is a file")
    path = Path(run_dir) / "checkpoint.pt"
    if not path.exists():
        raise FileNotFoundError(
            f"resume: no checkpoint at {path} (was the run started with checkpoint_every > 0?)"
        )
    ck = torch_load(path, "resume")
    if not isinstance(ck, dict) or "format_version" not in ck:
        raise ConfigError(f"resume: {path} is not an rknn-torch loop checkpoint")
    if ck["format_version"] != CHECKPOINT_VERSION:
        raise ConfigError(
            f"resume: {path} has format version {ck['format_version']}, this rknn-torch writes and "
            f"resumes version {CHECKPOINT_VERSION} (the saved state changed); rerun it from the start"
        )
    return ck


class _Tee:
    """Everything :func:`run` prints, also appended to ``<run dir>/run.log``."""

    def __init__(self, path: Path, quiet: bool) -> None:
        self.path, self.quiet = path, quiet

    def __call__(self, msg: str, err: bool = False, echo: bool = True) -> None:
        if echo and not self.quiet:
            print(msg, file=sys.stderr if err else sys.stdout, flush=True)
        with self.path.open("a") as fh:
            fh.write(msg + "\n")


class _StopOnSignal:
    """SIGINT/SIGTERM during a run: the next step does not start (the state stays consistent),
    the run saves a checkpoint and says how to resume. A second signal interrupts at once."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, object] = {}

    def __enter__(self) -> _StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:  # asked twice: stop now
            raise KeyboardInterrupt
        self.signum = signum

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def __call__(self) -> bool:
        return self.signum is not None


def run(
    cfg: DictConfig | dict, out_dir: str | Path, quiet: bool = False, overrides: list[str] | None = None
) -> dict:
    """Run one configuration and write its products into ``out_dir``; returns the metrics.

    Validation, the checkpoint load and the output-directory check all happen before the
    first step, so a bad input costs no simulation time. With ``checkpoint_every > 0`` the whole
    simulation state is saved to ``checkpoint.pt`` every that many steps; ``resume=<run dir>``
    continues such a run in its own directory, with its saved configuration, and gives exactly
    the trajectory and metrics of the uninterrupted run. SIGINT/SIGTERM (Ctrl-C) stops between two
    steps, saves ``checkpoint.pt`` with the trajectory so far and raises
    :class:`~rknn_torch.app.cli.Interrupted` with the ``resume=`` command; during the last step or
    while the results are written, it lets them be completed and then raises it. Everything printed is
    also appended to ``run.log``; TensorBoard's scalars are written as the run goes
    (``overrides``: the command line's, for the HParams columns).
    """
    from .cli import Interrupted
    from .sweep import resume_command

    plain = _plain(cfg)
    prior, wall0, ck = None, 0.0, None
    if plain.get("resume"):
        ck = load_checkpoint(plain["resume"])
        out_dir = Path(plain["resume"])
        plain = ck["config"]
        wall0 = float(ck["wall_s"])
    out_dir = Path(out_dir)
    check_own_sources(plain, out_dir)
    _check_writable(out_dir)
    say = _Tee(out_dir / "run.log", quiet)
    if plain.get("threads"):
        torch.set_num_threads(int(plain["threads"]))
    if ck is None:
        import_plant_module(plain)
        for line in adopt_init_network(plain):
            say(line)
    sim, plant, reference = build_simulation(plain)
    steps = int(plain["steps"] if plain["steps"] is not None else plain["reference"]["steps"])
    if ck is not None:
        sim.load_state_dict(ck["state"])
        prior = Trajectory(**ck["traj"])
        say(f"resuming {plain['name']} at step {sim.n} of {steps} in {out_dir}")
    ref_warnings = reference_warnings(plain["reference"], plant)
    for w in ref_warnings:
        say(f"WARNING: {w}", err=True)
    log = plain["logger"]
    every = int(plain.get("checkpoint_every") or 0)
    # a resume of a run that had finished writes its files again, but its TensorBoard run is
    # complete: no second figures and HParams row
    logged = ck is not None and sim.n >= steps and (out_dir / "metrics.json").is_file()
    tb = None
    if log["tensorboard"] and not logged:
        from .tensorboard import RunLogger

        tb = RunLogger(
            out_dir / "tb",
            [(s.name, s.unit) for s in plant.outputs],
            [(s.name, s.unit) for s in plant.inputs],
            list(sim.estimated),
            every=int(log["log_every"]),
            flush_every=int(log["flush_every"]),
            purge_step=sim.n if ck is not None else None,
        )

    bar = None
    if log["progress"] and not quiet:
        try:
            from tqdm import tqdm

            # disable=None: no bar when stdout is not a terminal (CI logs, job launchers)
            bar = tqdm(total=steps, initial=sim.n, desc=plain["name"], unit="step", leave=False, disable=None)
        except ImportError:  # pragma: no cover - tqdm is a dependency
            bar = None
    wall = time.perf_counter()

    def on_checkpoint(s: Simulation, tr: Trajectory) -> None:
        save_checkpoint(out_dir / "checkpoint.pt", plain, s, tr, wall0 + time.perf_counter() - wall)

    try:
        with _StopOnSignal() as stop:
            traj = sim.run(
                max(0, steps - sim.n),
                progress=(lambda n: bar.update(1)) if bar is not None else None,
                prior=prior,
                checkpoint_every=every,
                on_checkpoint=on_checkpoint,
                stop=stop,
                on_step=tb.step if tb is not None else None,
            )
    except BaseException:
        if tb is not None:
            tb.close()
        raise
    finally:
        if bar is not None:
            bar.close()
    wall = wall0 + time.perf_counter() - wall
    if stop.signum is not None and sim.n < steps:
        save_checkpoint(out_dir / "checkpoint.pt", plain, sim, traj, wall)
        if tb is not None:
            tb.close()
        name = signal.Signals(stop.signum).name
        msg = (
            f"{name}: stopped {plain['name']} at step {sim.n} of {steps}; its state and trajectory are in "
            f"{out_dir / 'checkpoint.pt'}.\nresume with: {resume_command(out_dir)}"
        )
        say(msg, echo=False)  # the caller shows it (the command line prints it and exits)
        raise Interrupted(msg)
    with _StopOnSignal() as late:  # Ctrl-C while the products are written: they are completed first
        metrics = _write_products(
            plain,
            sim,
            traj,
            out_dir,
            plant=plant,
            reference=reference,
            steps=steps,
            wall=wall,
            tb=tb,
            ref_warnings=ref_warnings,
            overrides=overrides,
        )
    (out_dir / "error.txt").unlink(missing_ok=True)  # an earlier failure of this run, now resumed
    say(summary(metrics, out_dir))
    signum = late.signum if late.signum is not None else stop.signum  # in the last step, or after it
    if signum is not None:  # the run is complete, but a sweep must not start its next job
        msg = f"{signal.Signals(signum).name}: arrived after the last step; the run's results are complete"
        say(msg, echo=False)
        raise Interrupted(msg)
    return metrics


def _write_products(
    plain: dict,
    sim: Simulation,
    traj: Trajectory,
    out_dir: Path,
    *,
    plant: Plant,
    reference: Constant | Staircase | Sinusoid,
    steps: int,
    wall: float,
    tb: RunLogger | None,
    ref_warnings: list[str],
    overrides: list[str] | None,
) -> dict:
    """The finished run's files (:func:`run`) in ``out_dir``: checkpoint, metrics, trajectory,
    weights, figures, TensorBoard's end (``tb``, None without a logger); returns the metrics.
    ``reference`` gives the set-point stretches the metrics are taken over, ``wall`` the run's
    seconds, ``ref_warnings`` the reference's warnings and ``overrides`` the command line's
    overrides (TensorBoard's HParams row)."""
    if plain.get("checkpoint_every"):
        save_checkpoint(out_dir / "checkpoint.pt", plain, sim, traj, wall)

    t_grid = torch.arange(steps, dtype=torch.float64) * plant.T_s
    stretches = reference.stretches(t_grid)
    amps = {n: law.amplitude for n, law in build_case(plain["case"]).param_laws.items()}
    lead = int(plain["controller"]["horizon"])
    metrics = compute_metrics(traj, plant, stretches, amps, lead=lead)
    metrics["wall_s"] = wall
    metrics["name"] = plain["name"]
    if ref_warnings:
        metrics["warnings"] = ref_warnings

    if active_grid(plain):
        rows = []
        for i, point in enumerate(grid_points(active_grid(plain))):
            mi = compute_metrics(slice_trajectory(traj, i), plant, stretches, amps, lead=lead)
            flat = {k: v for k, v in flatten_metrics(mi).items() if k.endswith("/mean")}
            rows.append({**{f"grid.{k}": v for k, v in point.items()}, **flat})
        metrics["grid"] = rows
        from .sweep import write_table

        write_table(rows, out_dir / "grid")

    payload = trajectory_payload(traj, plant)
    torch.save(payload, out_dir / "trajectory.pt")
    ctrl = sim.controller
    save_controller(
        out_dir / "controller.pt",
        ctrl.theta,
        plant.name,
        ctrl.features.names,
        plant.n_u,
        ctrl.config.controller.neurons,
        ctrl.config.controller.T_c,
        config=plain,
        with_prior=ctrl.with_prior,
    )
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=True))
    (out_dir / "config.json").write_text(json.dumps(plain, indent=2))

    figs = {}
    if plain["logger"]["figures"]:
        from ..figures import close_all, make_figures

        figs = make_figures(payload["traj"], payload["meta"], out_dir / "figures", title=figure_title(plain))
    if tb is not None:
        tb.finish(metrics, plain, figs, last_step=steps - 1, overrides=overrides)
    if figs:
        close_all(figs)
    return metrics


def figure_title(plain: dict) -> str:
    """The figures' title: the run's name, plant, case and reference."""
    return f"{plain['name']} — {plain['plant']['name']}, {plain['case']['name']} case, {plain['reference']['kind']} reference"


def _pct(v: float | None) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{100 * v:.3f} %"


def summary(metrics: dict, out_dir: Path) -> str:
    """A short human summary of a run's metrics, ending with a warning line for anything a user must
    not miss (non-finite steps, inputs saturated for long, environments that never recovered)."""
    lines = [
        f"run {metrics.get('name', '')}: {metrics['steps']} steps × {metrics['batch']} env in {metrics['wall_s']:.1f} s"
    ]
    for name, m in metrics["outputs"].items():
        sse = m.get("steady_state_rel_error", {}).get("worst")
        lines.append(
            f"  {name}: ISE {m['ise']['mean']:.4g}  IAE {m['iae']['mean']:.4g}  "
            f"rmse_late {m['rmse_late']['mean']:.3g}  steady-state rel. error {_pct(sse)}"
        )
    for name, m in metrics["inputs"].items():
        share = m.get("du_share_late", {}).get("mean")
        sat = m.get("saturated_share", {}).get("mean")
        lines.append(f"  {name}: δu share (2nd half) {_pct(share)}  at a bound {_pct(sat)} of the steps")
    for name, m in metrics.get("params", {}).items():
        rel = m.get("param_rel_rmse_late", {}).get("mean")
        lines.append(
            f"  {name}: estimate RMSE (2nd half) {m['rmse_late']['mean']:.4g} ({_pct(rel)} of amplitude)"
        )
    lm = metrics["loop_ms"]["total"]
    lines.append(
        f"  loop time per step: median {lm['median']:.2f} ms, max {lm['max']:.2f} ms; "
        f"non-finite steps {metrics['nonfinite_steps']['worst']:.0f}, bound violations {metrics['bound_violations']['worst']:.0f}"
    )
    jumps = metrics.get("counters", {}).get("retargets", {})
    if jumps.get("worst", 0.0) > 0:  # not a fault: the loop left a parked set-point (docs/robustness.md)
        lines.append(
            f"  retargets: {round(jumps['mean'] * metrics['batch'])} jumps to the model's steady-state input "
            f"(worst environment {jumps['worst']:.0f}): the K-step objective parked off a set-point"
        )
    lines.extend(warnings(metrics))
    lines.append(f"  files: {os.fspath(out_dir)}")
    return "\n".join(lines)


SATURATION_WARNING = 0.1
"""An input at a bound for more than this fraction of the run gets a warning in the summary."""


def warnings(metrics: dict) -> list[str]:
    """``WARNING: …`` lines for what a user must not miss in a run's metrics (empty when all is well)."""
    B = metrics["batch"]
    out = [f"  WARNING: {w}" for w in metrics.get("warnings", [])]  # the reference's, said at the start too
    nf = metrics["nonfinite_steps"]
    if nf["worst"] > 0:
        n_env = round(metrics.get("nonfinite_envs", {}).get("mean", 0.0) * B)
        out.append(
            f"  WARNING: non-finite steps (worst environment {nf['worst']:.0f} of {metrics['steps']}, "
            f"{n_env} of {B} environments): the guard held the input; see counters in metrics.json"
        )
    for name, m in metrics["inputs"].items():
        sat = m.get("saturated_share", {})
        if sat.get("worst", 0.0) > SATURATION_WARNING:
            out.append(
                f"  WARNING: {name} sat at a bound for {100 * sat['worst']:.0f} % of the run (worst environment; "
                f"mean {100 * sat['mean']:.0f} %): is the reference reachable within the input bounds?"
            )
    unrec = metrics.get("unrecovered", {})
    if unrec.get("worst", 0.0) > 0:
        out.append(
            f"  WARNING: {round(unrec['mean'] * B)} of {B} environments never recovered (still failing in the "
            "last 10 % of the run: non-finite, or parked at a bound more than 1 % off)"
        )
    return out


__all__ = ["OPERATIONS", "ConfigError", "build_simulation", "run", "summary", "validate"]
