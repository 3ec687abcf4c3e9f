"""Paper-style figures of a run (Fig. 8–24 layout), environment 0, from a saved trajectory.

Everything is drawn from the tensors a run saves (``trajectory.pt``), so ``report.py`` can
rebuild the figures of finished runs without re-running them.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

FIGURES = ("outputs", "controls", "corrections", "duty_share", "weights", "params")


def _time_label(meta: dict) -> str:
    return f"t [{meta['time_unit']}]"


def make_figures(traj: dict, meta: dict, out_dir: Path, env: int = 0) -> dict[str, plt.Figure]:
    """Build the figures; returns ``{name: Figure}`` (see :data:`FIGURES`).

    ``traj`` holds the trajectory tensors (``t, y, r, u, u_nn, du, theta, theta_hat, theta_true``),
    ``meta`` the plant's signal names/units and the estimated parameter names.
    """
    t = traj["t"].numpy()
    figs: dict[str, plt.Figure] = {}
    outs, ins = meta["outputs"], meta["inputs"]

    fig, axes = plt.subplots(len(outs), 1, figsize=(8, 2.6 * len(outs)), sharex=True, squeeze=False)
    for q, (name, unit) in enumerate(outs):
        ax = axes[q, 0]
        ax.plot(t, traj["r"][env, :, q].numpy(), "k--", lw=1.2, label=f"r ({name})")
        ax.plot(t, traj["y"][env, :, q].numpy(), lw=1.2, label=f"y ({name})")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel(_time_label(meta))
    fig.suptitle("System outputs and references")
    figs["outputs"] = fig

    fig, axes = plt.subplots(len(ins), 1, figsize=(8, 2.4 * len(ins)), sharex=True, squeeze=False)
    for j, (name, unit) in enumerate(ins):
        ax = axes[j, 0]
        ax.plot(t, traj["u"][env, :, j].numpy(), lw=1.2, label="u* applied")
        ax.plot(t, traj["u_nn"][env, :, j].numpy(), lw=0.9, ls=":", label="u_RK-NN")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel(_time_label(meta))
    fig.suptitle("Control signals")
    figs["controls"] = fig

    fig, axes = plt.subplots(len(ins), 1, figsize=(8, 2.4 * len(ins)), sharex=True, squeeze=False)
    for j, (name, unit) in enumerate(ins):
        axes[j, 0].plot(t, traj["du"][env, :, j].numpy(), lw=1.0)
        axes[j, 0].set_ylabel(f"δ{name} [{unit}]")
    axes[-1, 0].set_xlabel(_time_label(meta))
    fig.suptitle("Correction terms δu")
    figs["corrections"] = fig

    fig, axes = plt.subplots(len(ins), 1, figsize=(8, 2.4 * len(ins)), sharex=True, squeeze=False)
    for j, (name, _unit) in enumerate(ins):
        a, d = traj["u_nn"][env, :, j].abs(), traj["du"][env, :, j].abs()
        tot = (a + d).clamp_min(torch.finfo(a.dtype).tiny)
        ax = axes[j, 0]
        ax.stackplot(t, (a / tot).numpy(), (d / tot).numpy(), labels=["u_RK-NN", "δu"], alpha=0.8)
        ax.set_ylim(0, 1)
        ax.set_ylabel(f"share of {name}")
        ax.legend(loc="lower right", fontsize=8)
    axes[-1, 0].set_xlabel(_time_label(meta))
    fig.suptitle("Duty share of the RK-NN controller and the correction term")
    figs["duty_share"] = fig

    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.plot(t, traj["theta"][env].numpy(), lw=0.8)
    ax.set_xlabel(_time_label(meta))
    ax.set_ylabel("Θ (raw)")
    ax.set_title("Adaptation of the RK-NN weights Θ")
    figs["weights"] = fig

    if meta.get("estimated"):
        n = len(meta["estimated"])
        fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n), sharex=True, squeeze=False)
        for j, name in enumerate(meta["estimated"]):
            ax = axes[j, 0]
            ax.plot(t, traj["theta_true"][env, :, j].numpy(), "k--", lw=1.2, label=f"{name} true")
            ax.plot(t, traj["theta_hat"][env, :, j].numpy(), lw=1.2, label=f"{name} estimate")
            ax.set_ylabel(name)
            ax.legend(loc="best", fontsize=8)
        axes[-1, 0].set_xlabel(_time_label(meta))
        fig.suptitle("Uncertain parameter and its RK estimate")
        figs["params"] = fig

    out_dir.mkdir(parents=True, exist_ok=True)
    for name, f in figs.items():
        f.tight_layout()
        f.savefig(out_dir / f"{name}.png", dpi=110)
    return figs


def close_all(figs: dict[str, plt.Figure]) -> None:
    for f in figs.values():
        plt.close(f)
