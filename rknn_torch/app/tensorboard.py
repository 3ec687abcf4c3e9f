"""TensorBoard logging of a run, written while it runs: one tag layout for every run.

Per-step scalars (environment 0, physical units), step = sampling index n, flushed every
``logger.flush_every`` steps so that TensorBoard shows a run as it goes:

    output/<y name>        true output y_q            reference/<y name>   r_q
    measured/<y name>      the reading                control/<u name>     applied u*_r
    control_nn/<u name>    the controller's own u⁺_r  correction/<u name>  δu_r
    objective/F            F at u⁻ (eq. 2)            lm/mu                damping μ
    param/<θ name>         estimate θ̂                  param_true/<θ name>  true θ
    time_ms/<op>           time per Table 3 operation (ekf, estimator, prediction, lm, control_law, misc)

A custom-scalars layout puts each output with its reference and reading on one chart ("tracking")
and each input with the network's output ("inputs"). At the end: the figures (``figures/<name>``,
see :mod:`rknn_torch.figures`) and the HParams row: the swept keys and a few headline settings
as columns, the final metrics under ``metric/…`` (``add_hparams(..., run_name=".")`` keeps them in
the run's own directory, so the HParams tab shows one row per job of a sweep).
"""

from __future__ import annotations

import math
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

from ..sim.metrics import flatten_metrics

SCALAR_GROUPS = (
    "output",
    "reference",
    "measured",
    "control",
    "control_nn",
    "correction",
    "objective",
    "lm",
    "param",
    "param_true",
    "time_ms",
)

HEADLINE = (
    "name",
    "plant.name",
    "case.name",
    "reference.kind",
    "controller.horizon",
    "controller.neurons",
    "batch",
    "seed",
)
"""Settings every run's HParams row shows besides the keys its command line overrides."""


def flatten_config(cfg: dict, prefix: str = "") -> dict[str, float | int | str | bool]:
    """Nested config → ``{"controller.horizon": 5, …}``; lists and None become strings."""
    out: dict[str, float | int | str | bool] = {}
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_config(v, key + "."))
        elif isinstance(v, bool | int | float | str):
            out[key] = v
        else:
            out[key] = str(v)
    return out


def hparam_columns(cfg: dict, overrides: list[str] | None) -> dict[str, float | int | str | bool]:
    """The HParams columns: the keys the command line set (a group choice such as ``case=noise``
    shows as ``case.name``) and :data:`HEADLINE`, with their values in this run."""
    flat = flatten_config(cfg)
    keys = list(HEADLINE)
    for o in overrides or []:
        k = o.split("=", 1)[0].lstrip("+~")
        if k.startswith("hydra") or "/" in k:
            continue
        keys.append(k if k in flat else f"{k}.name")
    return {k: flat[k] for k in dict.fromkeys(keys) if k in flat}


def hparam_metrics(metrics: dict) -> dict[str, float]:
    """Final metrics for the HParams tab, prefixed ``metric/`` so they never clash with scalar tags."""
    flat = flatten_metrics({k: v for k, v in metrics.items() if k not in ("name",)})
    return {f"metric/{k}": v for k, v in flat.items() if math.isfinite(v)}


class RunLogger:
    """The TensorBoard event files of one run (module docstring).

    Args:
        tb_dir: the directory (``<run dir>/tb``); outputs, inputs: the plant's signals (name, unit);
        estimated: the estimated parameters' names; every: per-step scalars every that many steps;
        flush_every: write the event file to disk every that many steps; purge_step: a resumed
        run's first step — what an interrupted run logged from there on is hidden (TensorBoard's
        purge), so every step appears once.
    """

    def __init__(
        self,
        tb_dir: Path,
        outputs: list[tuple[str, str]],
        inputs: list[tuple[str, str]],
        estimated: list[str],
        every: int = 1,
        flush_every: int = 50,
        purge_step: int | None = None,
    ) -> None:
        self.w = SummaryWriter(log_dir=str(tb_dir), purge_step=purge_step)
        self.outs, self.ins, self.est = outputs, inputs, list(estimated)
        self.every, self.flush_every = max(1, every), max(1, flush_every)
        self.w.add_custom_scalars(
            {
                "tracking": {
                    f"{y} [{u}]": ["Multiline", [f"output/{y}", f"reference/{y}", f"measured/{y}"]]
                    for y, u in outputs
                },
                "inputs": {
                    f"{n} [{u}]": ["Multiline", [f"control/{n}", f"control_nn/{n}"]] for n, u in inputs
                },
            }
        )

    def step(self, n: int, rec: dict, times: dict[str, float]) -> None:
        """Log step ``n`` from the simulation's record (environment 0)."""
        if n % self.every:
            return
        w = self.w
        for q, (name, _) in enumerate(self.outs):
            w.add_scalar(f"output/{name}", float(rec["y"][0, q]), n)
            w.add_scalar(f"reference/{name}", float(rec["r"][0, q]), n)
            w.add_scalar(f"measured/{name}", float(rec["y_meas"][0, q]), n)
        for j, (name, _) in enumerate(self.ins):
            w.add_scalar(f"control/{name}", float(rec["u"][0, j]), n)
            w.add_scalar(f"control_nn/{name}", float(rec["u_nn"][0, j]), n)
            w.add_scalar(f"correction/{name}", float(rec["du"][0, j]), n)
        w.add_scalar("objective/F", float(rec["F"][0]), n)
        w.add_scalar("lm/mu", float(rec["mu"][0]), n)
        for j, name in enumerate(self.est):
            w.add_scalar(f"param/{name}", float(rec["theta_hat"][0, j]), n)
            w.add_scalar(f"param_true/{name}", float(rec["theta_true"][0, j]), n)
        for op, v in times.items():
            w.add_scalar(f"time_ms/{op}", float(v), n)
        if n % self.flush_every == 0:
            w.flush()

    def finish(
        self, metrics: dict, cfg: dict, figures: dict, last_step: int, overrides: list[str] | None = None
    ) -> None:
        """The figures and the HParams row; closes the files."""
        try:
            for name, fig in figures.items():
                self.w.add_figure(f"figures/{name}", fig, global_step=last_step, close=False)
            self.w.add_hparams(hparam_columns(cfg, overrides), hparam_metrics(metrics), run_name=".")
        finally:
            self.w.close()

    def close(self) -> None:
        self.w.close()
