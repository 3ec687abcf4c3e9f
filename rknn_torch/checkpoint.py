"""Controller checkpoints: the weights plus everything that says what they fit.

Format (``torch.save`` of a dict, version :data:`FORMAT_VERSION`): ``format_version``,
``plant``, ``features`` (Ω names), ``n_u``, ``neurons`` S, ``Z``, ``T_c``, ``theta (B, Z)``,
``config`` (plain dict, for the record), and ``prior``: True for the weights Θ_p of a frozen
offset-free prior law (:mod:`rknn_torch.control.prior`, loaded by ``controller.prior``) rather
than the network's Θ0 (absent in a checkpoint written before the key: a network's weights), and
``with_prior``: for a network's weights adapted with a prior law added (a run with
``controller.prior``), that prior's checkpoint path ("" for a prior given in Python), else None.
Loading checks plant, feature layout, neuron count and kind against the run and refuses a
mismatch with a message that says what differs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from .config import ConfigError

FORMAT_VERSION = 1


def save_controller(
    path: str | Path,
    theta: torch.Tensor,
    plant: str,
    features: tuple[str, ...],
    n_u: int,
    neurons: int,
    T_c: float,
    config: dict[str, Any] | None = None,
    prior: bool = False,
    with_prior: str | None = None,
) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "format_version": FORMAT_VERSION,
            "plant": plant,
            "features": list(features),
            "n_u": int(n_u),
            "neurons": int(neurons),
            "Z": int(theta.shape[-1]),
            "T_c": float(T_c),
            "theta": theta.detach().cpu(),
            "config": config or {},
            "prior": bool(prior),
            "with_prior": with_prior,
        },
        path,
    )
    return path


def read_controller(path: str | Path, key: str = "controller.init") -> dict[str, Any]:
    """A controller checkpoint as saved (no fit checks): ``FileNotFoundError`` if missing,
    :class:`ConfigError` if it is no checkpoint of this format (messages name ``key``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{key}: no checkpoint at {path}")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or "format_version" not in ck:
        raise ConfigError(f"{key}: {path} is not an rknn-torch controller checkpoint")
    if ck["format_version"] != FORMAT_VERSION:
        raise ConfigError(
            f"{key}: checkpoint format {ck['format_version']}, this version reads {FORMAT_VERSION}"
        )
    return ck


def is_prior(ck: dict[str, Any]) -> bool:
    """Whether a checkpoint (:func:`read_controller`) holds a prior law's weights."""
    return bool(ck.get("prior", False))


def load_controller(
    path: str | Path,
    plant: str,
    features: tuple[str, ...],
    neurons: int,
    batch: int | None = None,
    prior: bool = False,
) -> dict[str, Any]:
    """Load a checkpoint and check that it fits; ``theta`` is broadcast to ``batch`` if given.
    ``prior``: the checkpoint must hold a prior law's weights (else a network's).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming every mismatch.
    """
    path = Path(path)
    key = "controller.prior" if prior else "controller.init"
    ck = read_controller(path, key)
    if is_prior(ck) != prior:
        raise ConfigError(
            f"controller.init: checkpoint {path} holds a frozen prior law's weights, not a network's: "
            "controller.init takes it as one (RKNNController.from_checkpoint too), load_weights does not"
            if is_prior(ck)
            else f"controller.prior: checkpoint {path} holds a network's weights, not a prior law's: "
            "load it with controller.init"
        )
    diffs = []
    if ck["plant"] != plant:
        diffs.append(f"plant {ck['plant']!r} ≠ {plant!r}")
    if tuple(ck["features"]) != tuple(features):
        diffs.append(f"features {ck['features']} ≠ {list(features)}")
    if ck["neurons"] != neurons:
        diffs.append(f"neurons {ck['neurons']} ≠ {neurons}")
    if diffs:
        raise ConfigError(f"{key}: checkpoint {path} does not fit this run: " + "; ".join(diffs))
    theta = ck["theta"]
    if batch is not None:
        if theta.shape[0] == 1:
            theta = theta.expand(batch, -1).clone()
        elif theta.shape[0] != batch:
            raise ConfigError(
                f"{key}: checkpoint holds {theta.shape[0]} environments' weights, run has {batch}"
            )
    ck["theta"] = theta
    return ck


def warm_equals_cold(ck: dict[str, Any]) -> bool:
    """Whether a checkpoint (:func:`read_controller`) holds a pretraining's "warm start = cold
    start" — the cold start's own weights, not a fit."""
    summary = (ck.get("config") or {}).get("pretrain_summary") or {}
    return bool(summary.get("warm_equals_cold"))
