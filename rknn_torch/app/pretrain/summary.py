"""The pretraining's printed summary."""

from __future__ import annotations

import os
from pathlib import Path

from ...control.diagnostics import format_gain


def _percent(excess: float) -> str:
    """A relative excess as a signed percentage: whole percents, or three digits with an exponent
    beyond ±10⁵ % (an excess over a cold start whose error is exactly 0, divided by the smallest
    float, would otherwise print hundreds of digits)."""
    pct = 100.0 * excess
    return f"{pct:+.0f} %" if abs(pct) < 1e5 else f"{pct:+.3g} %"


def format_summary(summary: dict, path: Path) -> str:
    lines = [f"pretrain {summary['plant']}: {summary['wall_s']:.1f} s"]
    if summary.get("network_note"):
        lines.append(f"  {summary['network_note']}")
    if summary.get("hold_note"):
        lines.append(f"  {summary['hold_note']}")
    if summary.get("param_note"):
        lines.append(f"  {summary['param_note']}")
    for i, r in enumerate(summary["rounds"]):
        fits = "; ".join(
            f"from {f['start']} {f['loss_start']:.4g} → {f['loss_final']:.4g} ({f['fit_iterations']} LM iterations)"
            for f in r.get("fits", [r])
        )
        terms = [f"the imitation term β = {r['fit_imitation']:g}"] if r.get("fit_imitation") else []
        terms += [f"the rest-hold term γ = {r['fit_rest_hold']:g}"] if r.get("fit_rest_hold") else []
        term = f", losses with {' and '.join(terms)}" if terms else ""
        lines.append(
            f"  round {i + 1}: {r['samples']} samples (collect {r['collect_s']:.1f} s), fit on {r['fit_samples']} "
            f"(loss cold {r['loss_cold']:.4g}; {fits}; {r['fit_s']:.1f} s{term})"
        )
    v = summary.get("validation")
    if v:
        lines.append(
            "  selection (closed loop on fresh random staircases; early ISE per output, δu share per input):"
        )
        for row in v["candidates"]:
            mark = "*" if row["candidate"] == v["chosen"] else " "
            ise = ", ".join(f"{x:.3g}" for x in row["ise"])
            du = ", ".join(f"{x:.3g}" for x in row["du_share"])
            rat = ", ".join(f"{x:.3f}" for x in row["ise_ratio"])
            worst = row.get("worst_excess", 0.0)
            ok = "" if row["eligible"] else f"  ({row.get('why', 'not better')}: not eligible)"
            shifted = ""
            if "held_excess" in row:
                shifted += f"; held output {_percent(row['held_excess'])}"
            if "shifted_ise_ratio" in row:
                s_rat = ", ".join(f"{x:.3f}" for x in row["shifted_ise_ratio"])
                shifted += (
                    f"; parameters shifted: ISE ÷ cold [{s_rat}], worst environment "
                    f"{_percent(row['shifted_worst_excess'])}"
                )
            lines.append(
                f"   {mark} {row['candidate']:<14} δu share ÷ cold {row['fitness']:.3f}, ISE ÷ cold [{rat}], "
                f"worst environment {_percent(worst)}; ISE [{ise}], δu share [{du}]{shifted}{ok}"
            )
    if summary.get("verdict"):
        lines.append(f"  {summary['verdict']}")
    if summary.get("rest_gain") is not None:
        gain = format_gain(summary["rest_gain"])
        lines.append(
            f"  rest gain {gain}: the network's step per unit of u[n−1] − u_ss at the nominal rest point "
            "(0: offset-free; near −1: it resets u to the model's steady input, which δu fights on a plant "
            "whose parameters differ; see pretrain.validate_param_shift)"
        )
    lines.append(f"  checkpoint: {os.fspath(path)}")
    return "\n".join(lines)
