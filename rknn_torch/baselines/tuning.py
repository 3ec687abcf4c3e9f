"""Grid search of the PID gains (``python -m rknn_torch.baselines.tuning [plant …]``).

Protocol (the gains in :data:`rknn_torch.baselines.pid.TUNED_GAINS` come from it):

1. The plant's nominal staircase (``experiment=tts_nominal_staircase`` / ``vdv_nominal_staircase``,
   full length: 800 s / 50 h) — for the three tanks plus the constant reference (0.25, 0.2) m,
   see :data:`SCENARIOS` — PID on the RK-EKF's filtered outputs, every grid point one
   environment of one batched run.
2. Loop gains normalised by the steady-state gain G[q,q] of the paired loop (scaled units, see
   ``pid.py``): k_p = a/G, k_i = b/G, k_d = c/G, the same (a, b, c) for both loops.
3. Cost: Σ_q ISE_q / y_scale_q² (the ISE in scaled units, summed over the outputs).
   Selection, the knee rule: the least aggressive point — smallest a + b — whose cost is within
   TOL = 2 % of the best cost seen so far. Why not the plain minimum: on the three tanks the ISE
   has no interior minimum; it falls by 0.5 % from (a, b) = (20, 5) to a relay at (77, 80) and
   on (the rise is limited by the pump, not the gains), so the plain argmin is a bang-bang
   controller at the grid's edge.
4. k_d: c swept at the chosen (a, b), the same c for both loops (the smallest within TOL).
5. Refinement: each loop alone over (a, b) × {0.5, 0.7, 1, 1.4, 2} around its current point, the
   other loop fixed, knee rule; repeated (up to 4 rounds) until neither loop moves.

Measured (2 cores shared with other jobs; results copied into ``TUNED_GAINS``, the table is
beside it in ``pid.py``): three tanks 459 s, Van de Vusse 2117 s.
"""

from __future__ import annotations

import argparse
import itertools
import time

import torch

from .factory import compose_config, run_steps
from .pid import PIDConfig, PIDLoop

STEADY_GAIN = {"three_tank": (5.72, 4.42), "van_de_vusse": (43.6, 16.2)}
"""G[q,q] of ``pid.py``'s module docstring (scaled units)."""

EXPERIMENT = {"three_tank": "tts_nominal_staircase", "van_de_vusse": "vdv_nominal_staircase"}
SCENARIOS = {
    # the nominal staircase; for the three tanks also the constant reference (0.25, 0.2) m of
    # conf/plant (400 s), the only nominal scenario that steps r2 (the staircase holds r2, so a
    # staircase-only search tunes the y2 loop for disturbance rejection alone: measured, it then
    # overshoots a 5 cm r2 step by 2 cm and has not settled after 250 s)
    "three_tank": [
        ["experiment=tts_nominal_staircase"],
        ["experiment=tts_nominal_staircase", "reference=constant"],
    ],
    # Van de Vusse: T = 407.25 K in every scenario, the staircase steps C_B
    "van_de_vusse": [["experiment=vdv_nominal_staircase"]],
}

GRID_A = (0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)
GRID_B = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
GRID_C = (0.0, 0.25, 1.0, 4.0)  # swept at the best (a, b)
REFINE = (0.5, 0.7, 1.0, 1.4, 2.0)  # factors around the best a and b, per loop
ROUNDS = 4  # refinement rounds (each: loop 0, then loop 1), until neither loop moves
TOL = 0.02  # knee rule: the least aggressive point within 2 % of the best cost seen


def _run(plant: str, experiment_overrides: list[str], gains, steps=None):
    from ..runner import build_case, build_reference, loop_config

    cfg = compose_config([*experiment_overrides, "logger=none", f"batch={len(gains)}"])
    kp, ki, kd = (torch.tensor([g[i] for g in gains], dtype=torch.float64) for i in range(3))
    loop = PIDLoop(
        plant,
        build_case(cfg["case"]),
        build_reference(cfg["reference"]),
        loop_config(cfg),
        settings=PIDConfig(kp=kp, ki=ki, kd=kd),
        env_ids=torch.zeros(len(gains), dtype=torch.long),
    )
    tr = loop.run(steps or run_steps(cfg))
    pl = loop.plant
    e = pl.scale_y(tr.r) - pl.scale_y(tr.y)  # (G, T, Q) scaled
    cost = (e * e).sum((1, 2)) * pl.T_s  # Σ_q ISE_q / y_scale_q²
    return torch.where(torch.isfinite(cost), cost, torch.full_like(cost, float("inf")))


def evaluate(
    plant: str, gains: list[tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]], steps=None
):
    """Cost ``(G,)`` of every ``(kp, ki, kd)`` (per-output tuples): the scaled ISE summed over the
    tuning scenarios of ``plant`` (:data:`SCENARIOS`), each one batched run."""
    return sum(_run(plant, ov, gains, steps) for ov in SCENARIOS[plant])


def knee(cands: list[tuple], costs: torch.Tensor, best: float) -> int:
    """Index of the least aggressive candidate — smallest a + b — with cost ≤ (1 + TOL)·best."""
    ok = [i for i in range(len(cands)) if float(costs[i]) <= (1 + TOL) * best]
    return (
        min(ok, key=lambda i: (cands[i][0] + cands[i][1], float(costs[i])))
        if ok
        else int(torch.argmin(costs))
    )


def tune(plant: str, steps=None, verbose=True) -> dict:
    """Run the protocol of the module docstring for ``plant``; returns the gains and costs."""
    G = STEADY_GAIN[plant]
    t0 = time.perf_counter()

    def gains_of(a, b, c):
        def div(v):
            return tuple(x / g for x, g in zip(v, G, strict=True))

        return div(a), div(b), div(c)

    def say(*msg):
        if verbose:
            print(*msg, flush=True)

    pts = list(itertools.product(GRID_A, GRID_B))
    cost = evaluate(plant, [gains_of((a, a), (b, b), (0.0, 0.0)) for a, b in pts], steps)
    best = float(cost.min())
    order = torch.argsort(cost)
    say(f"{plant}: (a, b) grid of {len(pts)} points, c = 0, {time.perf_counter() - t0:.0f} s; best 5:")
    for i in order[:5]:
        say("   ", pts[int(i)], f"{float(cost[i]):.5g}")
    i0 = knee(pts, cost, best)
    a0, b0 = pts[i0]
    say(
        f"    knee (least aggressive within {100 * TOL:.0f} % of {best:.5g}): {pts[i0]} {float(cost[i0]):.5g}"
    )
    cc = evaluate(plant, [gains_of((a0, a0), (b0, b0), (c, c)) for c in GRID_C], steps)
    best = min(best, float(cc.min()))
    ok = [k for k in range(len(GRID_C)) if float(cc[k]) <= (1 + TOL) * best]
    k0 = min(ok) if ok else int(torch.argmin(cc))
    c0, cur = GRID_C[k0], float(cc[k0])
    say(f"    c sweep at (a, b) = ({a0}, {b0}): {[round(float(v), 5) for v in cc]} → c = {c0}")
    A, Bv, C = [a0, a0], [b0, b0], [c0, c0]
    for rnd in range(ROUNDS):
        moved = False
        for q in range(2):
            cand = [(A[q] * fa, Bv[q] * fb) for fa in REFINE for fb in REFINE]
            glist = []
            for a, b in cand:
                A2, B2 = list(A), list(Bv)
                A2[q], B2[q] = a, b
                glist.append(gains_of(A2, B2, C))
            cq = evaluate(plant, glist, steps)
            best = min(best, float(cq.min()))
            j = knee(cand, cq, best)
            if cand[j] != (A[q], Bv[q]):
                moved = True
                A[q], Bv[q] = cand[j]
            cur = float(cq[j])
            say(
                f"    round {rnd}, loop {q}: a = {A[q]:.4g}, b = {Bv[q]:.4g}, cost {cur:.5g} (best seen {best:.5g})"
            )
        if not moved:
            break
    kp, ki, kd = gains_of(A, Bv, C)
    out = {"a": A, "b": Bv, "c": C, "kp": kp, "ki": ki, "kd": kd, "cost": cur, "best_seen": best}
    out["seconds"] = time.perf_counter() - t0
    say(f"  {plant}: {out}")
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("plants", nargs="*", default=list(EXPERIMENT))
    ap.add_argument("--steps", type=int, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    for p in args.plants:
        tune(p, args.steps)


if __name__ == "__main__":
    main()
