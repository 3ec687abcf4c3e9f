"""Paper-style figures of a run (Fig. 8–24 layout), environment 0, from a saved trajectory.

Everything is drawn from the tensors a run saves (``trajectory.pt``), so ``report.py`` can
rebuild the figures of finished runs without re-running them. Each figure's title names the
run, plant, case and reference; axes carry the signals' units; the inputs' bounds are drawn; the
readings are shown beside the true outputs when they differ (the noise cases); and ``switches``
zooms into every set-point change, where a long run's transients are too fast to see.
:func:`overlay` draws several runs' outputs and inputs on one figure (``report.py``).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from matplotlib.ticker import ScalarFormatter  # noqa: E402

FIGURES = ("outputs", "controls", "corrections", "duty_share", "weights", "params", "switches")
ZOOM_BEFORE, ZOOM_AFTER = 0.05, 0.25  # a switch's panel: this share of the stretch before and after it
MAX_SWITCHES = 6


def _time_label(meta: dict) -> str:
    return f"t [{meta['time_unit']}]"


def _ticks(ax) -> None:
    """Readable numbers: scientific notation with a shared exponent for very small or large values
    (1e-4 m³/s shows as 1.0 ×10⁻⁴, not 0.000100), no offset."""
    fmt = ScalarFormatter(useMathText=True, useOffset=False)
    fmt.set_powerlimits((-3, 4))
    ax.yaxis.set_major_formatter(fmt)


def _bounds(ax, meta: dict, j: int) -> None:
    b = meta.get("u_bounds")
    if b:
        lo, hi = b[j]
        for v in (lo, hi):
            ax.axhline(v, color="0.5", lw=0.8, ls="-.", zorder=0)


def _title(fig, what: str, title: str | None) -> None:
    fig.suptitle(f"{what}\n{title}" if title else what, fontsize=10)


def _switches(r: torch.Tensor) -> list[int]:
    """Indices where the reference ``r (T, Q)`` changes (a staircase's switches)."""
    change = (r[1:] != r[:-1]).any(-1).nonzero().flatten()
    return (change + 1).tolist()


def make_figures(
    traj: dict, meta: dict, out_dir: Path, env: int = 0, title: str | None = None
) -> dict[str, plt.Figure]:
    """Build and save the figures; returns ``{name: Figure}`` (see :data:`FIGURES`).

    ``traj`` holds the trajectory tensors (``t, y, y_meas, r, u, u_nn, du, theta, theta_hat,
    theta_true``), ``meta`` the plant's signal names/units, ``u_bounds`` and the estimated
    parameter names; ``title`` names the run (plant, case, reference).
    """
    t = traj["t"].numpy()
    figs: dict[str, plt.Figure] = {}
    outs, ins = meta["outputs"], meta["inputs"]
    y, y_meas, r = traj["y"][env], traj["y_meas"][env], traj["r"][env]
    noisy = bool((torch.nan_to_num(y_meas - y).abs() > 0).any())

    fig, axes = plt.subplots(len(outs), 1, figsize=(8, 2.6 * len(outs)), sharex=True, squeeze=False)
    for q, (name, unit) in enumerate(outs):
        ax = axes[q, 0]
        if noisy:
            ax.plot(t, y_meas[:, q].numpy(), ".", ms=1.5, color="0.7", label="reading", zorder=0)
        ax.plot(t, r[:, q].numpy(), "k--", lw=1.2, label="reference")
        ax.plot(t, y[:, q].numpy(), lw=1.2, label="output")
        ax.set_ylabel(f"{name} [{unit}]")
        _ticks(ax)
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel(_time_label(meta))
    _title(fig, "System outputs and references", title)
    figs["outputs"] = fig

    fig, axes = plt.subplots(len(ins), 1, figsize=(8, 2.4 * len(ins)), sharex=True, squeeze=False)
    for j, (name, unit) in enumerate(ins):
        ax = axes[j, 0]
        _bounds(ax, meta, j)
        ax.plot(t, traj["u"][env, :, j].numpy(), lw=1.2, label="u* applied")
        ax.plot(t, traj["u_nn"][env, :, j].numpy(), lw=0.9, ls=":", label="u of the RK-NN")
        ax.set_ylabel(f"{name} [{unit}]")
        _ticks(ax)
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel(_time_label(meta))
    _title(fig, "Control signals (dash-dotted: the input bounds)", title)
    figs["controls"] = fig

    fig, axes = plt.subplots(len(ins), 1, figsize=(8, 2.4 * len(ins)), sharex=True, squeeze=False)
    for j, (name, unit) in enumerate(ins):
        axes[j, 0].plot(t, traj["du"][env, :, j].numpy(), lw=1.0)
        axes[j, 0].set_ylabel(f"δ{name} [{unit}]")
        _ticks(axes[j, 0])
    axes[-1, 0].set_xlabel(_time_label(meta))
    _title(fig, "Correction terms δu", title)
    figs["corrections"] = fig

    fig, axes = plt.subplots(len(ins), 1, figsize=(8, 2.4 * len(ins)), sharex=True, squeeze=False)
    for j, (name, _unit) in enumerate(ins):
        a, d = traj["u_nn"][env, :, j].abs(), traj["du"][env, :, j].abs()
        tot = (a + d).clamp_min(torch.finfo(a.dtype).tiny)
        ax = axes[j, 0]
        ax.stackplot(t, (a / tot).numpy(), (d / tot).numpy(), labels=["u of the RK-NN", "δu"], alpha=0.8)
        ax.set_ylim(0, 1)
        ax.set_ylabel(f"share of {name}")
        ax.legend(loc="lower right", fontsize=8)
    axes[-1, 0].set_xlabel(_time_label(meta))
    _title(fig, "Duty share of the RK-NN controller and the correction term", title)
    figs["duty_share"] = fig

    if traj["theta"].shape[-1] > 0:
        fig, ax = plt.subplots(figsize=(8, 3.2))
        ax.plot(t, traj["theta"][env].numpy(), lw=0.8)
        ax.set_xlabel(_time_label(meta))
        ax.set_ylabel("Θ (raw)")
        _title(fig, "Adaptation of the RK-NN weights Θ", title)
        figs["weights"] = fig

    if meta.get("estimated"):
        n = len(meta["estimated"])
        units = dict(meta.get("params", []))
        fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n), sharex=True, squeeze=False)
        for j, name in enumerate(meta["estimated"]):
            ax = axes[j, 0]
            ax.plot(t, traj["theta_true"][env, :, j].numpy(), "k--", lw=1.2, label=f"{name} true")
            ax.plot(t, traj["theta_hat"][env, :, j].numpy(), lw=1.2, label=f"{name} estimate")
            unit = units.get(name)
            ax.set_ylabel(f"{name} [{unit}]" if unit and unit not in ("-", "–") else name)
            _ticks(ax)
            ax.legend(loc="best", fontsize=8)
        axes[-1, 0].set_xlabel(_time_label(meta))
        _title(fig, "Uncertain parameter and its RK estimate", title)
        figs["params"] = fig

    switches = _switches(r)
    if switches and len(switches) <= 0.1 * len(t):  # a piecewise-constant reference (not a sinusoid)
        figs["switches"] = _switch_panels(t, y, y_meas if noisy else None, r, switches, meta, title)

    out_dir.mkdir(parents=True, exist_ok=True)
    for name, f in figs.items():
        f.tight_layout()
        f.savefig(out_dir / f"{name}.png", dpi=110)
    return figs


def _switch_panels(t, y, y_meas, r, switches: list[int], meta: dict, title: str | None) -> plt.Figure:
    """One column per set-point change (at most :data:`MAX_SWITCHES`), one row per output, each
    zoomed to the transient: from a little before the switch to a quarter of the next stretch."""
    outs = meta["outputs"]
    sw = switches[:MAX_SWITCHES]
    bounds = [0, *switches, len(t)]
    fig, axes = plt.subplots(len(outs), len(sw), figsize=(2.8 * len(sw) + 1, 2.3 * len(outs)), squeeze=False)
    for c, k in enumerate(sw):
        i = switches.index(k)
        prev_len = k - bounds[i]
        next_len = bounds[i + 2] - k
        a = max(0, k - max(2, int(ZOOM_BEFORE * prev_len)))
        b = min(len(t), k + max(10, int(ZOOM_AFTER * next_len)))
        for q, (name, unit) in enumerate(outs):
            ax = axes[q, c]
            if y_meas is not None:
                ax.plot(t[a:b], y_meas[a:b, q].numpy(), ".", ms=2, color="0.7", zorder=0)
            ax.plot(t[a:b], r[a:b, q].numpy(), "k--", lw=1.0)
            ax.plot(t[a:b], y[a:b, q].numpy(), lw=1.2)
            _ticks(ax)
            if c == 0:
                ax.set_ylabel(f"{name} [{unit}]")
            if q == 0:
                ax.set_title(f"switch at {t[k]:g} {meta['time_unit']}", fontsize=9)
            if q == len(outs) - 1:
                ax.set_xlabel(_time_label(meta))
    _title(fig, "Transients after each set-point change", title)
    return fig


def overlay(runs: list[tuple[str, dict, dict]], path: Path, env: int = 0) -> plt.Figure:
    """Outputs (with the first run's reference) and inputs of several runs on one figure.

    ``runs``: ``(label, traj, meta)`` of runs of the same plant (``trajectory.pt`` payloads).
    """
    label0, traj0, meta0 = runs[0]
    outs, ins = meta0["outputs"], meta0["inputs"]
    rows = len(outs) + len(ins)
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.2 * rows), sharex=True, squeeze=False)
    t0 = traj0["t"].numpy()
    for q, (name, unit) in enumerate(outs):
        ax = axes[q, 0]
        ax.plot(t0, traj0["r"][env, :, q].numpy(), "k--", lw=1.0, label="reference")
        for label, tr, _ in runs:
            ax.plot(tr["t"].numpy(), tr["y"][env, :, q].numpy(), lw=1.0, label=label)
        ax.set_ylabel(f"{name} [{unit}]")
        _ticks(ax)
    for j, (name, unit) in enumerate(ins):
        ax = axes[len(outs) + j, 0]
        _bounds(ax, meta0, j)
        for _label, tr, _ in runs:
            ax.plot(tr["t"].numpy(), tr["u"][env, :, j].numpy(), lw=0.9)
        ax.set_ylabel(f"{name} [{unit}]")
        _ticks(ax)
    axes[-1, 0].set_xlabel(_time_label(meta0))
    axes[0, 0].legend(loc="best", fontsize=7)
    _title(fig, f"{len(runs)} runs of {meta0['plant']} overlaid", None)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return fig


def close_all(figs: dict[str, plt.Figure]) -> None:
    for f in figs.values():
        plt.close(f)
