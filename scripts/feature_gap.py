"""How much of the K-step optimum can the network reach from its features? (docs/pretraining.md)

python scripts/feature_gap.py --threads 1                       # CSTR and three tanks, S = 4 and 8
python scripts/feature_gap.py --plants cstr --neurons 6

For each plant: the pretraining's collecting loop (``rknn_torch.app.pretrain``: the cold start on
random feasible staircases, nominal-model truth; ``--batch`` environments, ``--steps`` steps,
by default the pretraining's own: 300, the three tanks 900; positional arguments override the
pretraining's configuration, e.g. ``plant.pretrain_hold=null plant.pretrain_steps=null``)
gives one sample of the K-step objective per environment and step. A network is fitted to them
by the pretraining's pooled LM (``pooled_lm``, from a cold start, ``--fit-samples`` samples of
three quarters of the environments) twice: with the plant's features, and with the preview
errors ``pe<q>_<k>`` = r_q[n+k] − y_q[n], k = 1..K, added (``rknn_torch/control/features.py``).
On the held-out quarter it reports the share of the gap between holding u (the cold start's
u⁻) and the K-step optimum u_opt (Gauss–Newton to convergence) that the fitted network closes:

    gap closed = (F(hold) − F(fit)) ÷ (F(hold) − F(u_opt)),   F the mean K-step objective

100 % would be a network whose u⁻ is the optimum (δu = 0, the zero-δu limit); 0 % holding u.
Beside it, the distance the δu share sees: mean |u⁻ − u_box| ÷ mean |u[n−1] − u_box|, u_box the
optimum over the input box (what the loop's box-constrained δu moves to), for the K-step fit and
for the fit with the pretraining's imitation term β·mean ‖u⁻ − u_box‖² added
(``pretrain.fit_imitation``, ``--beta``): below 1, the network predicts the optimum better than
holding u does.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

import rknn_torch.app.pretrain as pt  # noqa: E402
from rknn_torch.app.compose import compose_config  # noqa: E402
from rknn_torch.control import RKNNNetwork  # noqa: E402
from rknn_torch.control.features import FeatureSpec, preview_features  # noqa: E402
from rknn_torch.control.objective import objective, stationary_point  # noqa: E402
from rknn_torch.noise import counter_normal  # noqa: E402
from rknn_torch.plants import make_plant  # noqa: E402


def samples_of(name: str, batch: int, steps: int | None, overrides: Sequence[str] = ()):
    """``(config, controller, samples, u_opt (M, R), u_box (M, R), env (M,))`` of the cold
    collecting loop (``steps`` None: the pretraining's own length; ``overrides`` of the
    pretraining configuration): u_opt each sample's optimum of its K-step objective (unbounded;
    the bound rows of F keep it near the box), u_box its optimum over the input box, env each
    sample's environment."""
    plain = compose_config([f"plant={name}", "logger=none", *overrides], config_name="pretrain")
    st = pt.settings_of(plain)
    shift = pt.collect_shift(st, plain["plant"])
    if shift > 0:  # the samples below are the nominal model's: say so rather than measure them
        raise ValueError(
            f"a collecting parameter shift (pretrain.collect_param_shift / plant.pretrain_param_shift "
            f"= {shift:g}) is not measured here: the feature gap is the nominal model's"
        )
    steps = st.steps if steps is None else steps
    plant = make_plant(name)
    lo, hi = pt.operating_range(plant, plain["plant"], st.range_margin)
    ids = torch.arange(batch)
    loop = pt.make_loop(
        plain, plant, pt.random_scenario(plant, lo, hi, steps, int(plain["seed"]), ids, st), ids, None
    )
    _, samples = pt.collect(loop, steps)
    ctrl = loop.controller
    problem, c = samples.problem(ctrl)
    u_opt = stationary_point(problem, c[:, : plant.n_u])  # every sample's K-step optimum
    u_box = pt.imitation_targets(problem)
    env = torch.arange(len(samples)) // steps
    return plain, ctrl, samples, u_opt, u_box, env


@dataclass
class Reach:
    """What a fitted network reaches on the held-out environments (module docstring)."""

    gap: float  # the gap closed, K-step objective
    distance: float  # mean |u⁻ − u_box| ÷ mean |u[n−1] − u_box|


def preview_errors(ctrl, samples) -> torch.Tensor:
    """``(M, Q·K)`` the features pe<q>_<k> of every sample, as a run's loop builds them."""
    pl, K = ctrl.plant, ctrl.config.controller.horizon
    names, R = ctrl.features.names, pl.n_u
    y = torch.stack([samples.c[:, R + names.index(f"y{q + 1}")] for q in range(pl.n_y)], -1)
    spec = FeatureSpec(preview_features(pl.n_y, K), pl.n_y, pl.n_u)
    unused = torch.full((len(samples), 3, pl.n_y), float("nan"), dtype=y.dtype)  # r[n], e: not read
    return spec.build(samples.c[:, :R], y, unused[:, 0], unused, samples.r)[:, R:]


def reach(
    plain,
    ctrl,
    samples,
    u_opt,
    u_box,
    env,
    c: torch.Tensor,
    neurons: int,
    fit_samples: int,
    beta: float = 0.0,
) -> Reach:
    """What a network of ``neurons`` on the features ``c (M, N)``, fitted by the pooled LM (with the
    imitation term of weight ``beta`` when > 0), reaches on the held-out environments."""
    R, N = ctrl.plant.n_u, c.shape[1]
    cc = plain["controller"]
    net = RKNNNetwork(R, N, neurons, T_c=float(cc["T_c"]))
    normals = counter_normal(0, torch.zeros(1, dtype=torch.long), 0, R * neurons + neurons * N, stream=2)
    offset = torch.zeros(N, dtype=torch.float64)
    offset[:R] = c[:, :R].mean(0)
    theta0 = net.init_weights(
        normals, cc["sigma0"], cc["center_scale"], cc["weight_scale"], center_offset=offset
    )
    train = (env % 4 != 0).nonzero().squeeze(-1)
    train = train[torch.randperm(train.numel(), generator=torch.Generator().manual_seed(0))[:fit_samples]]
    test = (env % 4 == 0).nonzero().squeeze(-1)
    train_problem = samples.problem(ctrl, train)[0]
    imitation = pt.Imitation(u_box[train], beta) if beta > 0 else None
    fit = pt.pooled_lm(net, train_problem, c[train], theta0, 100, imitation=imitation)
    problem = samples.problem(ctrl, test)[0]

    def loss(u: torch.Tensor) -> float:
        return float(objective(problem.residual(u)).mean())

    hold, best = loss(c[test, :R]), loss(u_opt[test])
    u = net.control(fit.theta.expand(test.numel(), -1), c[test])
    box = u_box[test]
    distance = float((u - box).abs().mean() / (c[test, :R] - box).abs().mean())
    return Reach(gap=(hold - loss(u)) / (hold - best), distance=distance)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of the pretraining configuration")
    ap.add_argument("--plants", nargs="+", default=["cstr", "three_tank"])
    ap.add_argument("--neurons", nargs="+", type=int, default=[4, 8])
    ap.add_argument("--batch", type=int, default=64, help="environments of the collecting loop")
    ap.add_argument(
        "--steps", type=int, default=None, help="its steps (default: the pretraining's, pretrain.steps)"
    )
    ap.add_argument("--fit-samples", type=int, default=4096)
    ap.add_argument("--beta", type=float, default=100.0, help="β of the imitation term")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if not args.beta > 0:
        ap.error(f"--beta: the imitation term's weight must be > 0, got {args.beta:g}")
    torch.set_num_threads(args.threads)
    lines = [
        f"| plant | S | features | gap closed | distance | with imitation (β = {args.beta:g}): gap closed | … distance |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in args.plants:
        try:
            plain, ctrl, samples, u_opt, u_box, env = samples_of(name, args.batch, args.steps, args.overrides)
        except ValueError as err:
            ap.error(str(err))
        with_preview = torch.cat([samples.c, preview_errors(ctrl, samples)], 1)
        for S in args.neurons:
            for label, c in (("the plant's", samples.c), ("+ `pe<q>_<k>`", with_preview)):
                k = reach(plain, ctrl, samples, u_opt, u_box, env, c, S, args.fit_samples)
                i = reach(plain, ctrl, samples, u_opt, u_box, env, c, S, args.fit_samples, args.beta)
                lines.append(
                    f"| {name} | {S} | {label} | {100 * k.gap:.0f} % | {k.distance:.2f} | "
                    f"{100 * i.gap:.0f} % | {i.distance:.2f} |"
                )
                print(lines[-1], file=sys.stderr)
    cmd = "python scripts/feature_gap.py " + " ".join(sys.argv[1:] if argv is None else argv)
    notes = [
        "- on held-out environments: gap closed in the K-step objective, distance = mean |u⁻ − u_box| ÷ "
        "mean |u[n−1] − u_box|",
        f"- command: `{cmd.strip()}`",
    ]
    print("\n".join([*lines, "", *notes]))
    return 0


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)
