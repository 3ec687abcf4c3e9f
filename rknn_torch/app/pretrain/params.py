"""The uncertain parameters' documented range (the plant's ``uncertain:`` section): the validation's
shifted parameters (``validate_param_shift``) and the collecting loop's draws
(``collect_param_shift``)."""

from __future__ import annotations

import torch

from ...plants import Plant
from .references import STREAM_PARAMS, counter_uniform
from .settings import PretrainSettings


def law_range(law: dict) -> tuple[float, float]:
    """Centre and half-width of a parameter law's documented range (the fields of
    :class:`~rknn_torch.scenarios.cases.ParameterLaw`): offset ± |amplitude| for a sinusoid, the
    span between offset and offset + amplitude for a step or a ramp, whatever its start."""
    from ...scenarios.cases import ParameterLaw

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
    v = counter_uniform(seed, env_ids, 0, len(laws), STREAM_PARAMS)
    return _params_in_range(plant, laws, shift, 2.0 * v - 1.0)


def param_features(laws: dict) -> list[str]:
    """``th_<name>`` for every parameter of ``laws`` (the plant's ``uncertain:`` section): the
    features a network trained with ``collect_param_shift`` > 0 reads θ̂ through."""
    return [f"th_{name}" for name in laws]


def param_note(plant: Plant, plain: dict, shift: float) -> str:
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
