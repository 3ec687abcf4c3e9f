"""The pretraining configuration's checks, before any work."""

from __future__ import annotations

import math

import torch
from omegaconf import OmegaConf

from ...plants import Plant, make_plant
from .params import law_range
from .settings import RUN_LENGTHS, length_source, resolve_run_lengths


def validate_pretrain(plain: dict) -> None:
    """Check the configuration before any work (the runs' checks plus the ``pretrain`` section)."""
    from ...config import ConfigError
    from ..runner import import_plant_module, validate
    from ..schema import RunConfig

    base = OmegaConf.to_container(OmegaConf.structured(RunConfig), resolve=True)
    run_like = {**base, **{k: plain[k] for k in ("plant", "case", "controller", "ekf", "estimator", "model")}}
    run_like.update(
        seed=plain["seed"],
        dtype=plain["dtype"],
        device=plain["device"],
        batch=1,
        threads=plain.get("threads"),
    )
    import_plant_module(run_like)
    try:  # the reference is not used by pretraining: the plant's steady output stands in for it
        plant = make_plant(plain["plant"]["name"])
        y0 = plant.g(*plant.steady_state(1, torch.float64))[0].tolist()
    except (KeyError, ValueError):  # an unknown plant: validate() names it
        y0 = []
    run_like["reference"] = {**base["reference"], "kind": "constant", "value": y0}
    rule = plain["controller"]["lm"].get("stall_rest_du")
    init = plain["controller"].get("init")  # before validate(), which adopts a prior's into controller.prior
    if init and plain["pretrain"].get("prior"):
        raise ConfigError("pretrain.prior: fits a prior for the cold start; leave controller.init null")
    validate(run_like, init_batch=False)  # its batch is the pretraining's: checked below
    # validate() adopts a controller.init checkpoint's network into ``plain`` (shared), which the
    # pretraining then loads; not a warm start's stall rule: every pretraining loop — the
    # selection's cold-start reference row among them — keeps a cold start's (null: 0)
    plain["controller"]["lm"]["stall_rest_du"] = rule
    raw = plain["pretrain"]
    st = resolve_run_lengths(raw, plain["plant"])  # the lengths the run will use

    def src(key: str) -> str:  # a run length the section leaves null: say whose value it is
        where = length_source(key, raw, plain["plant"])
        return "" if where == f"pretrain.{key}" else f" (from {where})"

    if plain["case"]["param_laws"] or plain["case"]["estimate"]:
        raise ConfigError("case: pretraining runs on the nominal model; use case=nominal or case=noise")
    if plain["estimator"].get("params") is not None:
        raise ConfigError(
            "estimator.params: pretraining runs on the nominal model and estimates nothing "
            "(pretrain.validate_param_shift runs the plant's estimator where it shifts); leave it null"
        )

    def need(ok: bool, key: str, constraint: str) -> None:
        if not ok:
            got = f"{st[key]!r}{src(key) if key in RUN_LENGTHS else ''}"
            raise ConfigError(f"pretrain.{key}: must be {constraint}, got {got}")

    need(st["batch"] >= 1, "batch", "≥ 1")
    if plain["controller"].get("init"):  # a network's warm start (a prior's is refused below)
        from ...checkpoint import fit_batch, read_controller

        fit_batch(read_controller(plain["controller"]["init"])["theta"], st["batch"])  # before any work
    need(st["steps"] >= 1, "steps", "≥ 1")
    need(
        1 <= st["hold_min"] <= st["hold_max"],
        "hold_min",
        f"in [1, hold_max = {st['hold_max']}{src('hold_max')}]",
    )
    need(st["range_margin"] >= 0, "range_margin", "≥ 0")
    need(st["max_jump"] >= 0, "max_jump", "≥ 0 (0 = anywhere in the range)")
    for key in ("single_change", "nominal_start", "start_at_rest"):
        need(0.0 <= st[key] <= 1.0, key, "in [0, 1]")
    need(0.0 <= st["u_margin"] < 0.5, "u_margin", "in [0, 0.5)")
    need(st["rounds"] >= 1, "rounds", "≥ 1")
    need(st["fit_iterations"] >= 0, "fit_iterations", "≥ 0")
    need(st["fit_mu0"] > 0, "fit_mu0", "> 0")
    need(st["fit_start"] in ("cold", "best", "pi"), "fit_start", "'cold', 'best' or 'pi'")
    if st["prior"]:
        need(
            st["fit_start"] == "pi",
            "fit_start",
            "pi with pretrain.prior (the prior is the PI start's network)",
        )
        need(
            st["rounds"] == 1, "rounds", "1 with pretrain.prior (a round collects with the network's weights)"
        )
    if plain["controller"].get("prior"):
        key = "controller.init" if init and plain["controller"]["prior"] == init else "controller.prior"
        raise ConfigError(
            f"{key}: {plain['controller']['prior']} holds a prior law; pretraining collects and selects "
            "without one (pretrain.prior=true fits one): leave it null"
        )
    need(st["fit_samples"] >= 0, "fit_samples", "≥ 0 (0 = all)")
    need(
        st["fit_imitation"] is None or (math.isfinite(st["fit_imitation"]) and st["fit_imitation"] >= 0),
        "fit_imitation",
        "null or a finite β ≥ 0",
    )
    beta = plain["plant"].get("pretrain_imitation", 0.0)
    if not (isinstance(beta, (int, float)) and math.isfinite(beta) and beta >= 0):
        raise ConfigError(f"plant.pretrain_imitation: must be a finite β ≥ 0, got {beta!r}")
    need(math.isfinite(st["fit_rest_hold"]) and st["fit_rest_hold"] >= 0, "fit_rest_hold", "a finite γ ≥ 0")
    need(st["validate_batch"] >= 0, "validate_batch", "≥ 0")
    need(st["validate_steps"] >= 1, "validate_steps", "≥ 1")
    need(
        isinstance(st["validate_held"], int) and st["validate_held"] >= 0,
        "validate_held",
        "a count ≥ 0 (0: no held-output staircases)",
    )
    need(st["select_ise_tol"] >= 0, "select_ise_tol", "≥ 0")
    need(st["select_worst_tol"] >= 0, "select_worst_tol", "≥ 0")
    need(0 <= st["select_min_gain"] < 1, "select_min_gain", "in [0, 1)")
    need(0.0 <= st["validate_param_shift"] <= 1.0, "validate_param_shift", "in [0, 1]")
    need(
        st["collect_param_shift"] is None or 0.0 <= st["collect_param_shift"] <= 1.0,
        "collect_param_shift",
        "null or in [0, 1]",
    )
    plant_shift = plain["plant"].get("pretrain_param_shift", 0.0)
    if not (
        isinstance(plant_shift, (int, float)) and not isinstance(plant_shift, bool) and 0 <= plant_shift <= 1
    ):
        raise ConfigError(f"plant.pretrain_param_shift: must be in [0, 1], got {plant_shift!r}")
    laws = plain["plant"].get("uncertain") or {}
    pname = plain["plant"]["name"]
    if st["collect_param_shift"] is None:
        collect, collect_key = plant_shift, "plant.pretrain_param_shift"
    else:
        collect, collect_key = st["collect_param_shift"], "pretrain.collect_param_shift"
    if collect > 0:
        _check_laws(plant, laws, pname, collect_key)
    if st["validate_param_shift"] > 0:
        _check_laws(plant, laws, pname, "pretrain.validate_param_shift")
        est = plain["plant"].get("uncertain_estimate") or []
        if not est:
            raise ConfigError(
                f"pretrain.validate_param_shift: plant {pname!r} names no parameters to estimate "
                "(plant.uncertain_estimate) where they are shifted"
            )
        need(st["validate_batch"] >= 2, "validate_batch", "≥ 2 with validate_param_shift > 0 (one per end)")
        try:
            plant.check_estimable(est)
        except ValueError as err:
            raise ConfigError(f"plant.uncertain_estimate: {err}") from None
    n_y = plant.n_y  # validate() has refused an unknown plant
    for key in ("r_min", "r_max"):
        need(st[key] is None or len(st[key]) == n_y, key, f"null or {n_y} values")
        need(st[key] is None or all(_finite(v) for v in st[key]), key, "null or finite numbers")
    if st["r_min"] is not None or st["r_max"] is not None:  # an empty range draws no reference
        from .references import operating_range

        lo, hi = operating_range(plant, plain["plant"], st["range_margin"])
        lo = list(st["r_min"]) if st["r_min"] is not None else lo
        hi = list(st["r_max"]) if st["r_max"] is not None else hi
        key = "r_max" if st["r_min"] is None else "r_min"
        other = {"r_min": "r_max", "r_max": "r_min"}[key]
        derived = (
            ""
            if st[other] is not None
            else f" (pretrain.{other} null: the derived range's {hi if key == 'r_min' else lo})"
        )
        for q, (a, b) in enumerate(zip(lo, hi, strict=True)):
            if a > b:
                raise ConfigError(
                    f"pretrain.{key}: must keep r_min ≤ r_max for every output, got r_min {a!r} > r_max "
                    f"{b!r} at output {q} ({plant.outputs[q].name}): pretrain.{key} = {st[key]}{derived}"
                )
    need(
        isinstance(st["newton_iterations"], int) and st["newton_iterations"] >= 1,
        "newton_iterations",
        "≥ 1 (the steady-state solves of the references' levels)",
    )
    scales = list(st["select_scales"])
    need(all(_finite(a) and a >= 0 for a in scales), "select_scales", "finite weight scales α ≥ 0")
    # empty: no fit is a candidate of the selection; with fit_start=pi the unfitted PI law still
    # is (a documented "no fitted candidate" pretraining), otherwise only the cold start is left
    need(
        bool(scales) or st["validate_batch"] == 0 or st["fit_start"] == "pi",
        "select_scales",
        f"non-empty with validate_batch > 0 and fit_start={st['fit_start']} (the selection's only "
        "candidate would be the cold start: the fit is never kept)",
    )
    if plain["controller"]["horizon"] > 63:
        raise ConfigError("controller.horizon: pretraining supports K ≤ 63")


def _finite(v: object) -> bool:
    """A finite real number (no bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_laws(plant: Plant, laws: dict, pname: str, key: str) -> None:
    """The plant's ``uncertain:`` section, which ``key`` (a parameter shift) draws from: present,
    naming the plant's parameters, each law with a range."""
    from ...config import ConfigError

    if not laws:
        raise ConfigError(
            f"{key}: plant {pname!r} documents no uncertain parameters (plant.uncertain) to shift"
        )
    for name in laws:
        if name not in plant.param_names:
            raise ConfigError(
                f"{key}: {name!r} (plant.uncertain) is not a parameter of plant {pname!r}: {list(plant.param_names)}"
            )
    for name, law in laws.items():
        try:
            law_range(law)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"plant.uncertain.{name}: {err}") from None
