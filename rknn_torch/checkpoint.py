"""Controller checkpoints: the weights plus everything that says what they fit.

Format (``torch.save`` of a dict, version :data:`FORMAT_VERSION`): ``format_version``,
``plant``, ``features`` (Ω names), ``n_u``, ``neurons`` S, ``Z``, ``T_c``, ``theta (B, Z)``,
``config`` (plain dict, for the record), and ``prior``: True for the weights Θ_p of a frozen
offset-free prior law (:mod:`rknn_torch.control.prior`, loaded by ``controller.prior``) rather
than the network's Θ0 (absent in a checkpoint written before the key: a network's weights), and
``with_prior``: for a network's weights adapted with a prior law added (a run with
``controller.prior``), that prior's checkpoint path ("" for a prior given in Python), else None.
Loading checks plant, feature layout, neuron count and kind against the run and refuses a
mismatch with a message that says what differs. A checkpoint written by :func:`scale_checkpoint`
(``scripts/scale_checkpoint.py``: some inputs' fitted laws weakened or held) records it in
``config["scaled_inputs"]``: ``{"source": path, "factors": {input: factor}}``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from .config import ConfigError

if TYPE_CHECKING:
    from .plants import Plant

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
    """Write a controller checkpoint (the module's format) to ``path``, whole or not at all: a
    ``.tmp`` file renamed over it, so an interrupted save keeps the old file."""
    path = Path(path)
    if path.is_dir():  # before the .tmp file: os.replace onto a directory fails after the write
        raise ConfigError(f"{path} is a directory; a controller checkpoint is written to a file")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(
        path.name + ".tmp"
    )  # written whole, then renamed: an interrupted save keeps the old file
    data = {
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
    }
    try:
        torch.save(data, tmp)
        os.replace(tmp, path)
    except BaseException:  # no stray .tmp file left behind
        tmp.unlink(missing_ok=True)
        raise
    return path


def read_controller(path: str | Path, key: str = "controller.init") -> dict[str, Any]:
    """A controller checkpoint as saved (no fit checks): ``FileNotFoundError`` if missing,
    :class:`ConfigError` if it is a directory, a file torch cannot read, a run's resume checkpoint
    (``checkpoint.pt``) or no checkpoint of this format (messages name ``key``)."""
    path = Path(path)
    ck = torch_load(path, key)
    if not isinstance(ck, dict) or "format_version" not in ck:
        raise ConfigError(f"{key}: {path} is not an rknn-torch controller checkpoint")
    if is_resume_checkpoint(ck):
        raise ConfigError(
            f"{key}: {path} is a run's resume checkpoint (its whole loop state), not a controller "
            f"checkpoint: continue that run with resume={path.parent}, or warm-start from the run's "
            f"controller.pt ({path.parent / 'controller.pt'})"
        )
    if ck["format_version"] != FORMAT_VERSION:
        raise ConfigError(
            f"{key}: checkpoint format {ck['format_version']}, this version reads {FORMAT_VERSION}"
        )
    missing = [k for k in ("plant", "features", "neurons", "theta") if k not in ck]
    if missing:
        raise ConfigError(f"{key}: {path} is an incomplete controller checkpoint (no {', '.join(missing)})")
    return ck


def torch_load(path: str | Path, key: str) -> Any:
    """``torch.load`` of a checkpoint file the user named under ``key``, on the CPU: a missing file
    is a ``FileNotFoundError``; a directory, or a file torch cannot read (empty, truncated, not
    written by ``torch.save``), a :class:`ConfigError` with the reason — a user's mistake, not
    a traceback."""
    path = Path(path)
    if path.is_dir():
        inside = path / "controller.pt"
        hint = f" (did you mean {inside}?)" if key != "resume" and inside.is_file() else ""
        raise ConfigError(f"{key}: {path} is a directory, not a checkpoint file{hint}")
    if not path.is_file():
        raise FileNotFoundError(f"{key}: no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except PermissionError:  # a user error the command line already shows in one line
        raise
    except Exception as err:  # noqa: BLE001 - a corrupt file raises many kinds (EOF, zip, pickle)
        text = str(err).strip()
        reason = text.splitlines()[0].split(". ")[0] if text else type(err).__name__
        if path.stat().st_size == 0:
            reason = "the file is empty"
        raise ConfigError(f"{key}: {path} is not a readable checkpoint ({reason})") from err


def is_resume_checkpoint(ck: Any) -> bool:
    """Whether a loaded file is a run's ``checkpoint.pt`` (what ``resume=`` reads: the loop state
    and the trajectory so far) rather than a controller checkpoint — a name easily confused."""
    return isinstance(ck, dict) and {"state", "traj", "config", "wall_s"} <= ck.keys() and "theta" not in ck


def check_not_source(out: str | Path, sources: Mapping[str, str | None], what: str) -> None:
    """Refuse (:class:`ConfigError`, before anything is written) a checkpoint ``out`` that ``what``
    would write over one of its own ``sources`` (key → path, e.g. ``controller.init``): the
    weights the work starts from would be lost."""
    out = Path(out)
    for key, src in sources.items():
        if not src:
            continue
        src_path = Path(src)
        same = out.resolve() == src_path.resolve()
        if not same and out.exists() and src_path.exists():
            same = os.path.samefile(out, src_path)
        if same:
            raise ConfigError(
                f"{key}: {src} is the file {what} writes ({out}), which would replace it: copy the "
                "checkpoint elsewhere, or choose another output directory"
            )


def check_output_file(out: str | Path, key: str, example: str = "controller.pt") -> Path:
    """The path of a file to write (a checkpoint, a script's Markdown), checked before any work:
    not empty, not a directory, and every existing ancestor a directory (:class:`ConfigError`
    naming ``key`` otherwise; ``example``: a file name the message suggests inside a directory)."""
    if not os.fspath(out).strip():
        raise ConfigError(f"{key}: the output path is empty; name the file to write")
    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"{key}: the output {out} is a directory; name a file (e.g. {out / example})")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(
                    f"{key}: the output {out} cannot be written ({parent} is a file, not a directory)"
                )
            break
    return out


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
    if batch is not None:
        ck["theta"] = fit_batch(ck["theta"], batch, key)
    return ck


def fit_batch(theta: torch.Tensor, batch: int, key: str = "controller.init") -> torch.Tensor:
    """A checkpoint's ``theta (1 or batch, Z)`` as ``(batch, Z)``: one row broadcast to every
    environment, ``batch`` rows kept; :class:`ConfigError` naming ``key`` for any other count."""
    if theta.shape[0] == 1:
        return theta.expand(batch, -1).clone()
    if theta.shape[0] != batch:
        raise ConfigError(f"{key}: checkpoint holds {theta.shape[0]} environments' weights, run has {batch}")
    return theta


def warm_equals_cold(ck: dict[str, Any]) -> bool:
    """Whether a checkpoint (:func:`read_controller`) holds a pretraining's "warm start = cold
    start" — the cold start's own weights, not a fit."""
    summary = (ck.get("config") or {}).get("pretrain_summary") or {}
    return bool(summary.get("warm_equals_cold"))


# ---- an input's fitted law weakened or held --------------------------------------------------
def input_factors(hold: Sequence[str], scale: Sequence[str]) -> dict[str, float]:
    """``--hold-inputs NAME …`` and ``--scale-inputs NAME=FACTOR …`` as one map input → factor
    (0 for a held input). :class:`ConfigError` for a malformed ``NAME=FACTOR``, a factor that is
    not a finite number ≥ 0, or an input named twice."""
    if isinstance(hold, str) or isinstance(scale, str):
        raise TypeError("input_factors: hold and scale are lists of strings, not a string")
    factors: dict[str, float] = {}
    for name, spec in [*((n, None) for n in hold), *(kv.partition("=")[::2] for kv in scale)]:
        if spec is None:  # --hold-inputs NAME
            if not name:
                raise ConfigError("--hold-inputs: expected input names, got ''")
            spec = "0"
        try:
            f = float(spec)
        except ValueError:
            f = math.nan
        if not name or not math.isfinite(f) or f < 0:
            raise ConfigError(
                f"--scale-inputs: expected INPUT=FACTOR with a finite FACTOR ≥ 0, got {name}={spec!r}"
            )
        if name in factors:
            raise ConfigError(f"--hold-inputs/--scale-inputs: input {name!r} named twice")
        factors[name] = f
    return factors


def scale_input_weights(
    plant: Plant, ck: dict[str, Any], theta: torch.Tensor, factors: Mapping[str, float]
) -> torch.Tensor:
    """``theta (B, Z)``, network weights of checkpoint ``ck``'s network (its ``neurons`` and
    ``features``), with the output weights of each input ``name`` of ``factors`` multiplied by
    ``factors[name]`` (centres, widths and the other inputs' weights kept; a new tensor).

    Each RK stage's slope of an input is a sum of the RBFs weighted by its output weights w_i,s —
    eqs. (64)–(65) — so a factor below 1 weakens its fitted law (not an exact scaling of the
    step: the later stages see the changed u); at 0 (set, not multiplied: exact zeros) its slopes
    are 0 for any features and the network holds it at u[n−1] from the first step, as a cold
    start does (W = 0). The online LM adapts every weight from there. Raises
    :class:`ConfigError` for a factor that is not a finite number ≥ 0, for an input ``plant``
    lacks, naming its inputs, and for a Θ whose size is not the checkpoint's network's."""
    from .control.rbf import RBFLayout

    for name, f in factors.items():
        if not isinstance(f, int | float) or not math.isfinite(f) or f < 0:
            raise ConfigError(f"the factor of {name!r} must be a finite number ≥ 0, got {f!r}")
    try:
        idx = plant.input_index(list(factors))
    except ValueError as err:
        raise ConfigError(str(err)) from None
    S, R = int(ck["neurons"]), plant.n_u
    layout = RBFLayout(S, R, R + len(ck["features"]))  # N = n_u + |Ω|: C[n] = [u[n−1]; Ω[n]]
    if layout.Z != theta.shape[-1]:
        raise ConfigError(
            f"Θ has {theta.shape[-1]} weights, not the {layout.Z} = S(R + N + 1) "
            f"of the checkpoint's network (S = {S}, R = {R}, N = {layout.N})"
        )
    out = theta.clone()
    w = layout.blocks(out)[0].view(-1, R, S)  # a view into out
    for i, f in zip(idx, factors.values(), strict=True):
        if f == 0:
            w[:, i, :] = 0.0
        else:
            w[:, i, :] *= f
    return out


def scale_checkpoint(
    source: str | Path,
    out: str | Path,
    factors: Mapping[str, float],
    *,
    plant: Plant | None = None,
    overwrite: bool = False,
) -> Path:
    """Write to ``out`` the network checkpoint ``source`` with some inputs' fitted laws weakened
    or held (:func:`scale_input_weights`; ``factors``: input name → factor ≥ 0, 0 holds it), for
    ``controller.init`` or :meth:`~rknn_torch.control.RKNNController.from_checkpoint`. Every
    other key is the source's; ``config["scaled_inputs"]`` records the source and the factors
    (a source that was itself scaled: the factors multiply, the source named is the first).
    ``plant``: the checkpoint's plant (default: the registered plant of its name).

    The source's pretraining summary, which describes the unscaled fit, moves to
    ``config["scaled_inputs"]["source_summary"]``; the source is recorded as a resolved path.

    Refused (:class:`ConfigError`, nothing written) where the result would mislead or lose
    something: a factor that is not a finite number ≥ 0, an input the plant lacks, a prior law's
    checkpoint (its weights are not a network's fitted law), a pretraining's "warm start = cold
    start" (the cold start's weights, W = 0: no law to scale), factors that change no weight,
    ``out`` naming ``source`` or the unscaled checkpoint it was scaled from (even with
    ``overwrite``), an existing ``out`` unless ``overwrite``, and an ``out`` that is empty, a
    directory or below a file (:func:`check_output_file`)."""
    out = check_output_file(out, "scale_checkpoint")
    source = Path(source)
    ck = read_controller(source, "scale_checkpoint")
    if is_prior(ck):
        raise ConfigError(f"scale_checkpoint: {source} holds a prior law, not the network's weights")
    if warm_equals_cold(ck):
        raise ConfigError(
            f"scale_checkpoint: {source} holds the cold start's weights (its pretraining found none "
            "better: warm start = cold start), whose output weights are 0: there is no fitted law to scale"
        )
    if not factors:
        raise ConfigError("scale_checkpoint: no input to scale or hold")
    if plant is None:
        from .plants import PLANTS, make_plant

        if ck["plant"] not in PLANTS:
            raise ConfigError(
                f"scale_checkpoint: {source} is a checkpoint of plant {ck['plant']!r}, which is not "
                f"registered (built-in: {sorted(PLANTS)}): import its module first, or pass the plant"
            )
        plant = make_plant(ck["plant"])
    if plant.name != ck["plant"]:
        raise ConfigError(
            f"scale_checkpoint: {source} is a checkpoint of plant {ck['plant']!r}, not {plant.name!r}"
        )
    try:
        theta = scale_input_weights(plant, ck, ck["theta"], factors)
    except ConfigError as err:
        raise ConfigError(f"scale_checkpoint: {source}: {err}") from None
    if torch.equal(theta, ck["theta"]):
        raise ConfigError(
            f"scale_checkpoint: the factors change no weight of {source} (its output weights of "
            f"{', '.join(factors)} are 0, or the factors 1)"
        )
    config = dict(ck.get("config") or {})
    before = config.pop("scaled_inputs", None) or {
        "source": str(source.resolve()),
        "factors": {},
        "source_summary": config.pop("pretrain_summary", None),
    }
    first = Path(before["source"])
    for kept, what in (
        (source, "the source checkpoint"),
        (first, f"the unscaled checkpoint {source} was made from"),
    ):
        if out.resolve() == kept.resolve():
            raise ConfigError(f"scale_checkpoint: the output {out} is {what}; name another file")
    if out.exists() and not overwrite:
        raise ConfigError(
            f"scale_checkpoint: {out} exists: name another file, or pass --overwrite (overwrite=True in Python)"
        )
    merged = dict(before["factors"])
    for name, f in factors.items():
        merged[name] = merged.get(name, 1.0) * float(f)
    config["scaled_inputs"] = {**before, "factors": merged}
    return save_controller(
        out,
        theta,
        ck["plant"],
        tuple(ck["features"]),
        ck["n_u"],
        ck["neurons"],
        ck["T_c"],
        config,
        with_prior=ck.get("with_prior"),
    )


def scaled_note(ck: dict[str, Any]) -> str | None:
    """What :func:`scale_checkpoint` did to checkpoint ``ck`` (:func:`read_controller`), in words,
    or None for a checkpoint it did not write."""
    scaled = (ck.get("config") or {}).get("scaled_inputs")
    if not scaled:
        return None
    held = [n for n, f in scaled["factors"].items() if f == 0]
    times = [f"{n} × {f:g}" for n, f in scaled["factors"].items() if f != 0 and f != 1]
    parts = ([f"the output weights of {', '.join(times)}"] if times else []) + (
        [f"{', '.join(held)} held at u[n−1] (output weights 0)"] if held else []
    )
    return f"{scaled['source']}'s weights with {' and '.join(parts) or 'its output weights as they were'}"
