"""Build any controller's closed loop from a plain (resolved) run config."""

from __future__ import annotations

import importlib.util
from typing import Any

from ..loop import ClosedLoop
from ..plants import Plant, make_plant
from ..runner import build_case, build_loop, build_reference, loop_config, validate

CONTROLLERS = ("rknn", "nmpc_rk", "pid", "dompc")
"""Every controller :func:`build_controller_loop` knows; ``dompc`` needs the ``compare`` extra."""


def dompc_available() -> bool:
    """True when do-mpc and CasADi are importable (the optional ``compare`` extra)."""
    return all(importlib.util.find_spec(m) is not None for m in ("do_mpc", "casadi"))


def available_controllers() -> tuple[str, ...]:
    """:data:`CONTROLLERS` less ``dompc`` when the extra is not installed."""
    return tuple(c for c in CONTROLLERS if c != "dompc" or dompc_available())


def build_controller_loop(name: str, cfg: dict, settings: Any = None) -> tuple[ClosedLoop, Plant, Any]:
    """``(loop, plant, reference)`` for controller ``name`` on the plain config ``cfg``.

    ``rknn`` is :func:`rknn_torch.runner.build_loop` itself; the baselines take the same validated
    config (plant, case, reference, EKF, estimator, simulator, seed, batch; the NMPC also the
    controller's K, λ, κ) and their own ``settings`` (None → the defaults of their config class).
    """
    if name == "rknn":
        return build_loop(cfg)
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; known: {list(CONTROLLERS)}")
    validate(cfg)
    plant = make_plant(cfg["plant"]["name"])
    reference = build_reference(cfg["reference"])
    case = build_case(cfg["case"])
    lc = loop_config(cfg)
    if name == "nmpc_rk":
        from .nmpc_rk import NMPCLoop

        loop = NMPCLoop(plant, case, reference, lc, settings=settings)
    elif name == "pid":
        from .pid import PIDLoop

        loop = PIDLoop(plant, case, reference, lc, settings=settings)
    else:
        if not dompc_available():
            raise ImportError(
                "controller 'dompc' needs the optional extra: pip install do-mpc casadi "
                "(see rknn_torch/baselines/dompc.py)"
            )
        from .dompc import DoMPCLoop

        loop = DoMPCLoop(plant, case, reference, lc, settings=settings)
    return loop, plant, reference


def compose_config(overrides: list[str] | tuple[str, ...] = (), conf_dir: str | None = None) -> dict:
    """The plain, resolved run config of ``conf/config.yaml`` with Hydra ``overrides``.

    ``conf_dir`` defaults to the repository's ``conf/`` (next to the package). The same
    ``compose`` pattern as the tests (no Hydra CLI, no output directory).
    """
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import rknn_torch.schema  # noqa: F401  (registers the structured-config schema)

    conf = Path(conf_dir) if conf_dir is not None else Path(__file__).resolve().parents[2] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


def run_steps(cfg: dict) -> int:
    """The number of steps of a plain config (``steps`` or the reference's length)."""
    return int(cfg["steps"] if cfg["steps"] is not None else cfg["reference"]["steps"])
