"""How much of the K-step optimum can the network reach from its features? (docs/pretraining.md)

python scripts/feature_gap.py --threads 1                       # CSTR and three tanks, S = 4 and 8
python scripts/feature_gap.py --plants cstr --neurons 6

For each plant: the pretraining's collecting loop (``rknn_torch.app.pretrain``: the cold start on
random feasible staircases, nominal-model truth; ``--batch`` environments, ``--steps`` steps)
gives one sample of the K-step objective per environment and step. A network is fitted to them
by the pretraining's pooled LM (``pooled_lm``, from a cold start, ``--fit-samples`` samples of
three quarters of the environments) twice: with the plant's features, and with the preview
errors ``pe<q>_<k>`` = r_q[n+k] − y_q[n], k = 1..K, added (``rknn_torch/control/features.py``).
On the held-out quarter it reports the share of the gap between holding u (the cold start's
u⁻) and the K-step optimum u_opt (Gauss–Newton to convergence) that the fitted network closes:

    gap closed = (F(hold) − F(fit)) ÷ (F(hold) − F(u_opt)),   F the mean K-step objective

100 % would be a network whose u⁻ is the optimum (δu = 0, the zero-δu limit); 0 % holding u.
"""

from __future__ import annotations

import argparse
import sys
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


def samples_of(name: str, batch: int, steps: int):
    """``(config, controller, samples, u_opt (M, R), env (M,))`` of the cold collecting loop: u_opt
    each sample's optimum of its K-step objective, env each sample's environment."""
    plain = compose_config([f"plant={name}", "logger=none"], config_name="pretrain")
    st = pt.PretrainSettings(**plain["pretrain"])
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
    env = torch.arange(len(samples)) // steps
    return plain, ctrl, samples, u_opt, env


def preview_errors(ctrl, samples) -> torch.Tensor:
    """``(M, Q·K)`` the features pe<q>_<k> of every sample, as a run's loop builds them."""
    pl, K = ctrl.plant, ctrl.config.controller.horizon
    names, R = ctrl.features.names, pl.n_u
    y = torch.stack([samples.c[:, R + names.index(f"y{q + 1}")] for q in range(pl.n_y)], -1)
    spec = FeatureSpec(preview_features(pl.n_y, K), pl.n_y, pl.n_u)
    unused = torch.full((len(samples), 3, pl.n_y), float("nan"), dtype=y.dtype)  # r[n], e: not read
    return spec.build(samples.c[:, :R], y, unused[:, 0], unused, samples.r)[:, R:]


def gap_closed(plain, ctrl, samples, u_opt, env, c: torch.Tensor, neurons: int, fit_samples: int) -> float:
    """The gap closed (module docstring) by a network of ``neurons`` on the features ``c (M, N)``."""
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
    fit = pt.pooled_lm(net, samples.problem(ctrl, train)[0], c[train], theta0, 100)
    problem = samples.problem(ctrl, test)[0]

    def loss(u: torch.Tensor) -> float:
        return float(objective(problem.residual(u)).mean())

    hold, best = loss(c[test, :R]), loss(u_opt[test])
    reached = loss(net.control(fit.theta.expand(test.numel(), -1), c[test]))
    return (hold - reached) / (hold - best)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", nargs="+", default=["cstr", "three_tank"])
    ap.add_argument("--neurons", nargs="+", type=int, default=[4, 8])
    ap.add_argument("--batch", type=int, default=64, help="environments of the collecting loop")
    ap.add_argument("--steps", type=int, default=300, help="its steps")
    ap.add_argument("--fit-samples", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    lines = [
        "| plant | S | the plant's features | … + preview errors `pe<q>_<k>` |",
        "|---|---|---|---|",
    ]
    for name in args.plants:
        plain, ctrl, samples, u_opt, env = samples_of(name, args.batch, args.steps)
        with_preview = torch.cat([samples.c, preview_errors(ctrl, samples)], 1)
        for S in args.neurons:
            plain_gap = gap_closed(plain, ctrl, samples, u_opt, env, samples.c, S, args.fit_samples)
            prev_gap = gap_closed(plain, ctrl, samples, u_opt, env, with_preview, S, args.fit_samples)
            lines.append(f"| {name} | {S} | {100 * plain_gap:.0f} % | {100 * prev_gap:.0f} % |")
            print(lines[-1], file=sys.stderr)
    cmd = "python scripts/feature_gap.py " + " ".join(sys.argv[1:] if argv is None else argv)
    print("\n".join([*lines, "", f"- gap closed on held-out environments; command: `{cmd.strip()}`"]))
    return 0


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)
