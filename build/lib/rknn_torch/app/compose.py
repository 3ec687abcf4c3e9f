"""Where the Hydra configuration lives, and a run config composed without Hydra's command line.

``conf/`` of the checkout ships inside the package as ``rknn_torch.conf`` (``pyproject.toml``), so
:data:`CONFIG_MODULE` works from an installed package as well as from the checkout. A user's own
configuration (a plant added outside the checkout) joins through ``conf_dir``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

CONFIG_MODULE = "rknn_torch.conf"
"""The Python package that holds ``config.yaml``, ``pretrain.yaml`` and the config groups."""

CONFIG_PATH = "pkg://" + CONFIG_MODULE
"""The same, as a Hydra ``config_path`` (what the scripts' ``@hydra.main`` use)."""


def conf_dir() -> Path:
    """The directory of :data:`CONFIG_MODULE` on disk (the checkout's ``conf/`` in an editable install)."""
    import importlib.resources

    return Path(str(importlib.resources.files(CONFIG_MODULE)))


def experiments() -> list[str]:
    """The names of ``conf/experiment/*.yaml``."""
    return sorted(p.stem for p in (conf_dir() / "experiment").glob("*.yaml"))


def compose_config(
    overrides: Sequence[str] = (), config_name: str = "config", extra_dir: str | Path | None = None
) -> dict:
    """The plain, resolved config of ``<config_name>.yaml`` with Hydra ``overrides`` (no command line,
    no output directory). ``extra_dir``: a directory whose groups are searched after the package's
    (e.g. a user's ``conf/plant/<name>.yaml`` outside the checkout)."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from . import pretrain, schema  # noqa: F401  (register the structured schemas)

    ov = list(overrides)
    if extra_dir is not None:
        ov.append(f"hydra.searchpath=[file://{Path(extra_dir).resolve()}]")
    with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=ov)
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


def run_steps(cfg: dict) -> int:
    """The number of steps of a plain run config (``steps`` or the reference's length)."""
    return int(cfg["steps"] if cfg["steps"] is not None else cfg["reference"]["steps"])
