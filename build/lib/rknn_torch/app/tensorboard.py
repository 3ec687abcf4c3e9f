"""TensorBoard logging of a run: one tag layout for every run (documented in the README).

Per-step scalars (environment 0, physical units), step = sampling index n:

    output/<y name>        true output y_q            reference/<y name>   r_q
    measured/<y name>      measurement (noisy)        control/<u name>     applied u*_r
    control_nn/<u name>    network output u⁺_r        correction/<u name>  δu_r
    objective/F            F at u⁻ (eq. 2)            lm/mu                damping μ
    param/<θ name>         estimate θ̂                  param_true/<θ name>  true θ
    time_ms/<op>           time per Table 3 operation (ekf, estimator, prediction, lm, control_law, misc)

Images: ``figures/<name>`` (see :mod:`rknn_torch.figures`). HParams: the flattened config and the
final metrics under ``metric/…`` (``add_hparams(..., run_name=".")`` keeps them in the run's own
directory, so the HParams tab shows one row per job of a sweep).
"""

from __future__ import annotations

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


def hparam_metrics(metrics: dict) -> dict[str, float]:
    """Final metrics for the HParams tab, prefixed ``metric/`` so they never clash with scalar tags."""
    flat = flatten_metrics({k: v for k, v in metrics.items() if k not in ("name",)})
    return {f"metric/{k}": v for k, v in flat.items()}


def log_run(tb_dir: Path, payload: dict, metrics: dict, cfg: dict, figures: dict, every: int = 1) -> None:
    """Write the scalars, figures and hparams of one finished run into ``tb_dir``."""
    traj, meta = payload["traj"], payload["meta"]
    w = SummaryWriter(log_dir=str(tb_dir))
    try:
        outs = [n for n, _ in meta["outputs"]]
        ins = [n for n, _ in meta["inputs"]]
        T = traj["t"].shape[0]
        env = 0
        for n in range(0, T, max(1, every)):
            for q, name in enumerate(outs):
                w.add_scalar(f"output/{name}", float(traj["y"][env, n, q]), n)
                w.add_scalar(f"reference/{name}", float(traj["r"][env, n, q]), n)
                w.add_scalar(f"measured/{name}", float(traj["y_meas"][env, n, q]), n)
            for j, name in enumerate(ins):
                w.add_scalar(f"control/{name}", float(traj["u"][env, n, j]), n)
                w.add_scalar(f"control_nn/{name}", float(traj["u_nn"][env, n, j]), n)
                w.add_scalar(f"correction/{name}", float(traj["du"][env, n, j]), n)
            w.add_scalar("objective/F", float(traj["F"][env, n]), n)
            w.add_scalar("lm/mu", float(traj["mu"][env, n]), n)
            for j, name in enumerate(meta["estimated"]):
                w.add_scalar(f"param/{name}", float(traj["theta_hat"][env, n, j]), n)
                w.add_scalar(f"param_true/{name}", float(traj["theta_true"][env, n, j]), n)
            for op, v in traj["times_ms"].items():
                w.add_scalar(f"time_ms/{op}", float(v[n]), n)
        for name, fig in figures.items():
            w.add_figure(f"figures/{name}", fig, global_step=T - 1, close=False)
        w.add_hparams(flatten_config(cfg), hparam_metrics(metrics), run_name=".")
    finally:
        w.close()
