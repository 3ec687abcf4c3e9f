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
import time
import typing
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from .checkpoint import load_controller, save_controller
from .config import ControllerConfig, EKFConfig, EstimatorConfig, LoopConfig, ModelConfig, SimConfig
from .control.features import PAPER_FEATURES, FeatureSpec
from .control.lm import LMConfig
from .jacobians import METHODS
from .loop import GRID_KEYS, OPERATIONS, ClosedLoop, Trajectory, slice_trajectory
from .metrics import compute_metrics, flatten_metrics
from .plants import PLANTS, Plant, make_plant
from .scenarios.cases import Case, SinusoidalLaw
from .scenarios.references import make_reference


class ConfigError(ValueError):
    """A configuration value out of range; the message names the key and the constraint."""


def _plain(cfg: Any) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    if is_dataclass(cfg):
        return asdict(cfg)
    return dict(cfg)


def _require(ok: bool, key: str, constraint: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{key}: must be {constraint}, got {value!r}")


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


def validate(cfg: dict) -> None:
    """Check every key and range constraint before any work starts (raises :class:`ConfigError`)."""
    check_keys(cfg)
    pname = cfg["plant"]["name"]
    _require(pname in PLANTS, "plant.name", f"one of {sorted(PLANTS)}", pname)
    plant = make_plant(pname)
    c = cfg["controller"]
    _require(c["horizon"] >= 1, "controller.horizon", "≥ 1 (K)", c["horizon"])
    _require(c["neurons"] >= 1, "controller.neurons", "≥ 1 (S)", c["neurons"])
    _require(c["sigma0"] > 1e-3, "controller.sigma0", "> σ_min = 1e-3 (σ₀ > 0)", c["sigma0"])
    _require(c["T_c"] > 0, "controller.T_c", "> 0", c["T_c"])
    _require(c["center_scale"] >= 0, "controller.center_scale", "≥ 0", c["center_scale"])
    _require(c["bound_penalty"] >= 0, "controller.bound_penalty", "≥ 0", c["bound_penalty"])
    _require(c["correction_reg"] >= 0, "controller.correction_reg", "≥ 0", c["correction_reg"])
    _require(
        c["feature_source"] in ("filtered", "measured"),
        "controller.feature_source",
        "'filtered' or 'measured'",
        c["feature_source"],
    )
    _require(
        c["correction_order"] in ("paper", "post"),
        "controller.correction_order",
        "'paper' or 'post'",
        c["correction_order"],
    )
    if c["lam"] is not None:
        _require(
            len(c["lam"]) == plant.n_u and all(v >= 0 for v in c["lam"]),
            "controller.lam",
            f"{plant.n_u} values ≥ 0 (one per input)",
            c["lam"],
        )
    if c["features"] is not None:
        try:
            FeatureSpec(tuple(c["features"]), plant.n_y, plant.n_u)
        except ValueError as err:
            raise ConfigError(f"controller.features: {err}") from None
    lm = c["lm"]
    _require(lm["mu_min"] > 0, "controller.lm.mu_min", "> 0", lm["mu_min"])
    _require(
        lm["mu_min"] <= lm["mu_max"],
        "controller.lm.mu_min",
        f"≤ controller.lm.mu_max = {lm['mu_max']} (lower bound above upper)",
        lm["mu_min"],
    )
    _require(
        lm["mu_min"] <= lm["mu0"] <= lm["mu_max"],
        "controller.lm.mu0",
        f"within [mu_min, mu_max] = [{lm['mu_min']}, {lm['mu_max']}]",
        lm["mu0"],
    )
    _require(lm["iterations"] >= 1, "controller.lm.iterations", "≥ 1", lm["iterations"])
    _require(lm["epsilon"] >= 0, "controller.lm.epsilon", "≥ 0", lm["epsilon"])
    _require(lm["max_step"] >= 0, "controller.lm.max_step", "≥ 0 (0 = no cap)", lm["max_step"])
    _require(
        lm["stall_patience"] >= 0, "controller.lm.stall_patience", "≥ 0 (0 = never)", lm["stall_patience"]
    )
    _require(
        lm["jacobian"] in ("structured", "full"),
        "controller.lm.jacobian",
        "'structured' or 'full'",
        lm["jacobian"],
    )
    _require(
        cfg["model"]["derivatives"] in METHODS,
        "model.derivatives",
        " or ".join(repr(m) for m in METHODS),
        cfg["model"]["derivatives"],
    )
    case = cfg["case"]
    ns = case["noise_std"]
    _require(all(s >= 0 for s in ns), "case.noise_std", "≥ 0 (no negative noise)", ns)
    _require(len(ns) in (0, plant.n_y), "case.noise_std", f"empty or {plant.n_y} values", ns)
    for name in case["param_laws"]:
        _require(
            name in plant.param_names, f"case.param_laws.{name}", f"one of {list(plant.param_names)}", name
        )
    est = cfg["estimator"]["params"] if cfg["estimator"]["params"] is not None else case["estimate"]
    for name in est:
        _require(
            name in plant.estimable,
            "estimator.params" if cfg["estimator"]["params"] is not None else "case.estimate",
            f"an estimable parameter of {pname} {list(plant.estimable)} (unknown parameter name)",
            name,
        )
    g = cfg["estimator"]["gain"]
    _require(0 < g <= 1, "estimator.gain", "in (0, 1]", g)
    ref = cfg["reference"]
    _require(
        ref["kind"] in ("staircase", "sinusoid", "constant"),
        "reference.kind",
        "staircase|sinusoid|constant",
        ref["kind"],
    )
    steps = cfg["steps"] if cfg["steps"] is not None else ref["steps"]
    _require(steps >= 1, "steps", "≥ 1", steps)
    _require(cfg["batch"] >= 1, "batch", "≥ 1", cfg["batch"])
    from .faults import Fault

    for i, f in enumerate(cfg.get("faults") or []):
        try:
            Fault(**f)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"faults[{i}]: {err}") from None
    _require(cfg.get("checkpoint_every", 0) >= 0, "checkpoint_every", "≥ 0", cfg.get("checkpoint_every"))
    grid = active_grid(cfg)
    for k, vals in grid.items():
        _require(
            k in GRID_KEYS, f"grid.{k}", f"one of {list(GRID_KEYS)} (a per-environment hyperparameter)", k
        )
        _require(len(vals) >= 1, f"grid.{k}", "a non-empty list", vals)
        if k in ("sigma0",):
            _require(all(v > 1e-3 for v in vals), f"grid.{k}", "> σ_min = 1e-3", vals)
        elif k in ("T_c", "mu0"):
            _require(all(v > 0 for v in vals), f"grid.{k}", "> 0", vals)
        else:
            _require(all(v >= 0 for v in vals), f"grid.{k}", "≥ 0", vals)
    if grid:
        _require(
            cfg["batch"] == 1,
            "batch",
            "1 when a grid is given (one environment per grid point)",
            cfg["batch"],
        )
    _require(cfg["logger"]["log_every"] >= 1, "logger.log_every", "≥ 1", cfg["logger"]["log_every"])
    _require(cfg["dtype"] in ("float64", "float32"), "dtype", "'float64' or 'float32'", cfg["dtype"])
    _require(cfg["sim"]["substeps"] >= 1, "sim.substeps", "≥ 1", cfg["sim"]["substeps"])
    _require(cfg["model"]["substeps"] >= 1, "model.substeps", "≥ 1", cfg["model"]["substeps"])
    from .integrators import TABLEAUX

    _require(
        cfg["model"]["tableau"] in TABLEAUX,
        "model.tableau",
        f"one of {sorted(TABLEAUX)}",
        cfg["model"]["tableau"],
    )
    for key in ("q_std", "r_std", "p0_std", "x0_error"):
        v = cfg["ekf"][key]
        if v is None:
            continue
        n = plant.n_y if key == "r_std" else plant.n_x
        _require(len(v) == n, f"ekf.{key}", f"{n} values", v)
        if key != "x0_error":
            _require(all(s >= 0 for s in v), f"ekf.{key}", "≥ 0", v)


def build_reference(ref: dict):
    kind = ref["kind"]
    if kind == "staircase":
        return make_reference(kind, times=ref["times"], levels=ref["levels"])
    if kind == "sinusoid":
        return make_reference(kind, offset=ref["offset"], amplitude=ref["amplitude"], period=ref["period"])
    return make_reference(kind, value=ref["value"])


def build_case(case: dict) -> Case:
    laws = {n: SinusoidalLaw(**law) for n, law in case["param_laws"].items()}
    return Case(
        name=case["name"],
        noise_std=tuple(case["noise_std"]),
        param_laws=laws,
        estimate=tuple(case["estimate"]),
    )


def loop_config(cfg: dict) -> LoopConfig:
    c = dict(cfg["controller"])
    c["lm"] = LMConfig(**c["lm"])
    return LoopConfig(
        controller=ControllerConfig(**c),
        ekf=EKFConfig(**cfg["ekf"]),
        estimator=EstimatorConfig(**cfg["estimator"]),
        sim=SimConfig(**cfg["sim"]),
        model=ModelConfig(**cfg["model"]),
        faults=[dict(f) for f in cfg.get("faults") or []],
        seed=int(cfg["seed"]),
        batch=int(cfg["batch"]),
        dtype=cfg["dtype"],
        device=cfg["device"],
    )


def active_grid(cfg: dict) -> dict[str, list[float]]:
    """The swept hyperparameters of ``cfg["grid"]`` (those with a non-empty list)."""
    return {k: list(v) for k, v in (cfg.get("grid") or {}).items() if v}


def grid_points(grid: dict[str, list[float]]) -> list[dict[str, float]]:
    """The cartesian product of a grid, in row-major order of its keys."""
    import itertools

    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(grid[k] for k in keys))]


def build_loop(cfg: dict) -> tuple[ClosedLoop, Plant, Any]:
    """Validate and build the closed loop of a plain (resolved) config dict.

    With ``cfg["grid"]`` the loop runs one environment per grid point, every one with
    environment id 0 (so each sees exactly the noise a separate run with the same seed sees).
    """
    validate(cfg)
    plant = make_plant(cfg["plant"]["name"])
    reference = build_reference(cfg["reference"])
    lc = loop_config(cfg)
    grid = active_grid(cfg)
    per_env, env_ids = None, None
    if grid:
        points = grid_points(grid)
        lc.batch = len(points)
        per_env = {k: torch.tensor([p[k] for p in points], dtype=torch.float64) for k in grid}
        env_ids = torch.zeros(lc.batch, dtype=torch.long)
    theta0 = None
    if cfg["controller"]["init"]:
        feats = tuple(cfg["controller"]["features"] or PAPER_FEATURES[plant.name])
        ck = load_controller(cfg["controller"]["init"], plant.name, feats, lc.controller.neurons, lc.batch)
        theta0 = ck["theta"]
    loop = ClosedLoop(
        plant, build_case(cfg["case"]), reference, lc, theta0=theta0, env_ids=env_ids, per_env=per_env
    )
    return loop, plant, reference


def trajectory_payload(traj: Trajectory, plant: Plant) -> dict:
    """What a run saves for report.py: the trajectory tensors and the plant's signal metadata."""
    data = {
        k: getattr(traj, k)
        for k in (
            "t",
            "y",
            "y_meas",
            "r",
            "u",
            "u_nn",
            "du",
            "theta_hat",
            "theta_true",
            "F",
            "mu",
            "theta",
            "x",
            "x_hat",
        )
    }
    data["times_ms"] = traj.times_ms
    data["counters"] = traj.counters
    meta = {
        "plant": plant.name,
        "time_unit": plant.time_unit,
        "T_s": plant.T_s,
        "outputs": [(s.name, s.unit) for s in plant.outputs],
        "inputs": [(s.name, s.unit) for s in plant.inputs],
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


CHECKPOINT_VERSION = 2
"""2: the loop state holds the stall-restart state (``theta_init``, ``lm_state.stall_run``/``resets``)
and the config ``model.derivatives``/``controller.lm.stall_patience``; version-1 checkpoints
(before them) cannot be resumed exactly and are refused."""


def save_checkpoint(path: Path, plain: dict, loop: ClosedLoop, traj: Trajectory, wall: float) -> None:
    """Write the whole loop state and the trajectory so far, atomically (a kill leaves the old one)."""
    data = {
        "format_version": CHECKPOINT_VERSION,
        "config": plain,
        "state": loop.state_dict(),
        "traj": {f.name: getattr(traj, f.name) for f in dataclasses.fields(Trajectory)},
        "wall_s": wall,
    }
    tmp = path.with_suffix(".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)


def load_checkpoint(run_dir: str | Path) -> dict:
    """Read ``<run_dir>/checkpoint.pt``; clear errors for a missing or foreign file."""
    path = Path(run_dir) / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(
            f"resume: no checkpoint at {path} (was the run started with checkpoint_every > 0?)"
        )
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or "format_version" not in ck:
        raise ValueError(f"resume: {path} is not an rknn-torch loop checkpoint")
    if ck["format_version"] != CHECKPOINT_VERSION:
        raise ValueError(
            f"resume: {path} has format version {ck['format_version']}, this rknn-torch writes and "
            f"resumes version {CHECKPOINT_VERSION} (the loop state changed); rerun it from the start"
        )
    return ck


def run(cfg: DictConfig | dict, out_dir: str | Path, quiet: bool = False) -> dict:
    """Run one configuration and write its products into ``out_dir``; returns the metrics.

    Validation, the checkpoint load and the output-directory check all happen before the
    first step, so a bad input costs no simulation time. With ``checkpoint_every > 0`` the whole
    loop state is saved to ``checkpoint.pt`` every that many steps; ``resume=<run dir>`` continues
    such a run in its own directory, with its saved configuration, and gives exactly the
    trajectory and metrics of the uninterrupted run.
    """
    plain = _plain(cfg)
    prior, wall0, ck = None, 0.0, None
    if plain.get("resume"):
        ck = load_checkpoint(plain["resume"])
        out_dir = Path(plain["resume"])
        plain = ck["config"]
        wall0 = float(ck["wall_s"])
    out_dir = Path(out_dir)
    _check_writable(out_dir)
    if plain.get("threads"):
        torch.set_num_threads(int(plain["threads"]))
    loop, plant, reference = build_loop(plain)
    steps = int(plain["steps"] if plain["steps"] is not None else plain["reference"]["steps"])
    if ck is not None:
        loop.load_state_dict(ck["state"])
        prior = Trajectory(**ck["traj"])
        if not quiet:
            print(f"resuming {plain['name']} at step {loop.n} of {steps} in {out_dir}")
    log = plain["logger"]
    every = int(plain.get("checkpoint_every") or 0)

    bar = None
    if log["progress"] and not quiet:
        try:
            from tqdm import tqdm

            # disable=None: no bar when stdout is not a terminal (CI logs, job launchers)
            bar = tqdm(
                total=steps, initial=loop.n, desc=plain["name"], unit="step", leave=False, disable=None
            )
        except ImportError:  # pragma: no cover - tqdm is a dependency
            bar = None
    wall = time.perf_counter()

    def on_checkpoint(lp: ClosedLoop, tr: Trajectory) -> None:
        save_checkpoint(out_dir / "checkpoint.pt", plain, lp, tr, wall0 + time.perf_counter() - wall)

    traj = loop.run(
        max(0, steps - loop.n),
        progress=(lambda n: bar.update(1)) if bar is not None else None,
        prior=prior,
        checkpoint_every=every,
        on_checkpoint=on_checkpoint,
    )
    wall = wall0 + time.perf_counter() - wall
    if bar is not None:
        bar.close()
    if every:
        save_checkpoint(out_dir / "checkpoint.pt", plain, loop, traj, wall)

    t_grid = torch.arange(steps, dtype=torch.float64) * plant.T_s
    stretches = reference.stretches(t_grid)
    amps = {n: law["amplitude"] for n, law in plain["case"]["param_laws"].items()}
    metrics = compute_metrics(traj, plant, stretches, amps)
    metrics["wall_s"] = wall
    metrics["name"] = plain["name"]

    if active_grid(plain):
        rows = []
        for i, point in enumerate(grid_points(active_grid(plain))):
            mi = compute_metrics(slice_trajectory(traj, i), plant, stretches, amps)
            flat = {k: v for k, v in flatten_metrics(mi).items() if k.endswith("/mean")}
            rows.append({**{f"grid.{k}": v for k, v in point.items()}, **flat})
        metrics["grid"] = rows
        from .sweep import write_table

        write_table(rows, out_dir / "grid")

    payload = trajectory_payload(traj, plant)
    torch.save(payload, out_dir / "trajectory.pt")
    save_controller(
        out_dir / "controller.pt",
        loop.theta,
        plant.name,
        loop.features.names,
        plant.n_u,
        loop.cfg.controller.neurons,
        loop.cfg.controller.T_c,
        config=plain,
    )
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=True))
    (out_dir / "config.json").write_text(json.dumps(plain, indent=2))

    figs = {}
    if log["figures"]:
        from .figures import close_all, make_figures

        figs = make_figures(payload["traj"], payload["meta"], out_dir / "figures")
    if log["tensorboard"]:
        from .tensorboard import log_run

        log_run(out_dir / "tb", payload, metrics, plain, figs, every=int(log["log_every"]))
    if figs:
        close_all(figs)
    if not quiet:
        print(summary(metrics, out_dir))
    return metrics


def summary(metrics: dict, out_dir: Path) -> str:
    """A short human summary of a run's metrics."""
    lines = [
        f"run {metrics.get('name', '')}: {metrics['steps']} steps × {metrics['batch']} env in {metrics['wall_s']:.1f} s"
    ]
    for name, m in metrics["outputs"].items():
        sse = m.get("steady_state_rel_error", {}).get("worst", math.nan)
        lines.append(
            f"  {name}: ISE {m['ise']['mean']:.4g}  IAE {m['iae']['mean']:.4g}  "
            f"rmse_late {m['rmse_late']['mean']:.3g}  steady-state rel. error {100 * sse:.3f} %"
        )
    for name, m in metrics["inputs"].items():
        lines.append(f"  {name}: δu share (2nd half) {100 * m['du_share_late']['mean']:.2f} %")
    for name, m in metrics.get("params", {}).items():
        rel = m.get("param_rel_rmse_late", {}).get("mean", math.nan)
        lines.append(
            f"  {name}: estimate RMSE (2nd half) {m['rmse_late']['mean']:.4g} ({100 * rel:.2f} % of amplitude)"
        )
    lm = metrics["loop_ms"]["total"]
    lines.append(
        f"  loop time per step: median {lm['median']:.2f} ms, max {lm['max']:.2f} ms; "
        f"non-finite steps {metrics['nonfinite_steps']['worst']:.0f}, bound violations {metrics['bound_violations']['worst']:.0f}"
    )
    lines.append(f"  files: {os.fspath(out_dir)}")
    return "\n".join(lines)


__all__ = ["OPERATIONS", "ConfigError", "build_loop", "run", "summary", "validate", "flatten_metrics"]
