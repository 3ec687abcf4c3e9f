"""The default ``f_jac`` of a plant without hand partials: forward-mode ``torch.func``, compiled
once per shape (:class:`rknn_torch.autodiff.CompiledJacobians`), against the built-in plants'
hand-derived partials (themselves checked against central differences in test_plants.py) and
against eager reverse mode; and where it must fall back to eager."""

from __future__ import annotations

import warnings

import pytest
import torch

from rknn_torch.autodiff import torch_func_f_jac
from rknn_torch.plants import make_plant
from rknn_torch.plants.base import HeldDynamics, Plant
from rknn_torch.plants.cstr import CSTR

DT = torch.float64


def generic(base: type[Plant], **attrs) -> Plant:
    """``base`` with its hand partials hidden: what a user's plant with only f and g runs."""
    return type(f"Generic{base.__name__}", (base,), {"f_jac": Plant.f_jac, **attrs})()


def points(plant: Plant, B: int = 3, seed: int = 0):
    xs, us = plant.steady_state(1, DT)
    g = torch.Generator().manual_seed(seed)
    x = xs * (1 + 0.05 * (torch.rand(B, xs.shape[1], generator=g, dtype=DT) - 0.5))
    lo, hi = (torch.tensor(b, dtype=DT) for b in (plant.u_min, plant.u_max))
    u = lo + (hi - lo) * (0.2 + 0.6 * torch.rand(B, us.shape[1], generator=g, dtype=DT))
    return x, u, plant.nominal_params(B, DT)


def close(a, b, what: str, rtol: float = 1e-12) -> None:
    if b is None:
        assert a is None, what
        return
    scale = b.abs().amax(-1, keepdim=True).clamp_min(1e-300)
    err = float(((a - b).abs() / scale).max())
    assert err < rtol, f"{what}: relative error {err:.1e}"


@pytest.mark.parametrize(
    "name",
    [
        pytest.param("cstr", marks=pytest.mark.slow),
        pytest.param("van_de_vusse", marks=pytest.mark.slow),
        pytest.param("three_tank", marks=pytest.mark.slow),
    ],
)  # 7–12 s each, all three in CI's slow stage (by default the closed-loop test below compares the same)
def test_the_compiled_default_equals_the_hand_partials(name):
    hand = make_plant(name)
    pl = generic(type(hand))
    assert type(pl.hold(*points(pl)[1:])) is HeldDynamics, "hidden partials: the held dynamics delegate too"
    x, u, p = points(hand)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback would warn
        for wrt in ("x", "u", "p"):
            got, ref = pl.f_jac(x, u, p, wrt), hand.f_jac(x, u, p, wrt)
            for i, (a, b) in enumerate(zip(got, ref, strict=True)):
                close(a, b, f"{name} wrt={wrt} output {i}")
    used = pl.__dict__["_compiled_jacobians"]
    assert used.compiled and all(fn is not None for fn in used.compiled.values()) and not used.failures


def test_eager_where_a_compiled_graph_cannot_serve_and_when_turned_off():
    """Arguments that require grad (autograd through f_jac) and ``compile_jacobians = False`` take
    the eager reverse-mode path — the earlier default, bit for bit."""
    pl = generic(CSTR)
    x, u, p = points(pl)
    ref = torch_func_f_jac(pl.f, x, u, p, "u")
    xg = x.clone().requires_grad_(True)
    got = pl.f_jac(xg, u, p, "u")
    assert all(torch.equal(a.detach(), b) for a, b in zip(got, ref, strict=True))
    got[1].sum().backward()  # differentiable: the eager path kept the graph
    assert xg.grad is not None and torch.isfinite(xg.grad).all()
    off = generic(CSTR, compile_jacobians=False)
    assert all(torch.equal(a, b) for a, b in zip(off.f_jac(x, u, p, "u"), ref, strict=True))
    assert "_compiled_jacobians" not in off.__dict__, "turned off: nothing compiled"


class BranchyCSTR(CSTR):
    """An f with data-dependent Python control flow: a graph cannot hold it (fullgraph refuses)."""

    f_jac = Plant.f_jac

    def f(self, x, u, p):
        out = super().f(x, u, p)
        if float(x[:, 0].sum()) > -1.0:  # always true here, but only known at run time
            out = out * 1.0
        return out


def test_an_f_that_cannot_be_compiled_falls_back_to_eager_with_one_warning():
    pl = BranchyCSTR()
    x, u, p = points(pl)
    ref = torch_func_f_jac(pl.f, x, u, p, "x")
    with pytest.warns(RuntimeWarning, match="compiled torch.func partials failed"):
        got = pl.f_jac(x, u, p, "x")
    assert all((a is None and b is None) or torch.equal(a, b) for a, b in zip(got, ref, strict=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no second warning, no second attempt
        pl.f_jac(x, u, p, "x")
        again = pl.f_jac(x[:2], u[:2], p[:2], "u")  # another key: eager straight away
    state = pl.__dict__["_compiled_jacobians"]
    assert state.disabled and len(state.compiled) == 1
    ref = torch_func_f_jac(pl.f, x[:2], u[:2], p[:2], "u")
    assert all(torch.equal(a, b) for a, b in zip(again, ref, strict=True))


def test_a_closed_loop_with_the_compiled_default_matches_the_hand_partials():
    """20 steps of the CSTR staircase, B = 2, with and without hand partials: the same trajectory
    to round-off (the derivatives agree to 1e-13; the loop does not amplify it)."""
    import rknn_torch as rk
    from rknn_torch.app.compose import compose_config
    from rknn_torch.app.runner import build_case, build_simulation, rknn_config

    plain = compose_config(["experiment=cstr_nominal_staircase", "logger=none", "batch=2"])
    _, _, reference = build_simulation(plain)
    trajs = []
    for plant in (make_plant("cstr"), generic(CSTR)):
        ctrl = rk.RKNNController(plant, rknn_config(plain), batch=2)
        trajs.append(rk.Simulation(ctrl, build_case(plain["case"]), reference).run(20))
    a, b = trajs
    torch.testing.assert_close(b.y, a.y, rtol=1e-9, atol=0)
    torch.testing.assert_close(b.u, a.u, rtol=1e-9, atol=1e-12)


class HiddenCSTR(CSTR):
    """The CSTR without its hand partials, importable (pickle needs the class by name)."""

    f_jac = Plant.f_jac


def test_a_plant_with_compiled_partials_pickles_copies_and_is_freed():
    import copy
    import gc
    import pickle
    import weakref

    pl = HiddenCSTR()
    x, u, p = points(pl)
    pl.f_jac(x, u, p, "x")
    assert "_compiled_jacobians" in pl.__dict__
    for clone in (copy.deepcopy(pl), pickle.loads(pickle.dumps(pl))):
        assert "_compiled_jacobians" not in clone.__dict__
        assert all(
            torch.equal(a, b)
            for a, b in zip(clone.f_jac(x, u, p, "x")[1:2], pl.f_jac(x, u, p, "x")[1:2], strict=True)
        )
    ref = weakref.ref(pl)
    del pl
    gc.collect()
    assert ref() is None, "the compiled partials must not keep their plant alive"
