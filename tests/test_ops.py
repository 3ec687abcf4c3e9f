"""rknn_torch.ops against numpy: the reductions (sum, isfinite) and the compiled step's small kernels
(closed-form solves, baddbmm, the EKF's positive-definiteness check)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rknn_torch import ops
from rknn_torch.ops import finite_rows, sum_last


@pytest.mark.parametrize("shape", [(1, 1), (7, 2), (5, 3, 3), (4, 2, 10), (3, 26)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sum_last_is_the_sum_over_the_last_dimension(shape, dtype):
    x = np.random.default_rng(3).normal(size=shape)
    got = sum_last(torch.from_numpy(x).to(dtype))
    tol = 1e-13 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(got.double().numpy(), x.sum(-1), rtol=tol, atol=tol)
    assert sum_last(torch.from_numpy(x).to(dtype), keepdim=True).shape == (*shape[:-1], 1)


def test_sum_last_of_a_non_contiguous_view():
    x = torch.randn(6, 4, 3, dtype=torch.float64)
    view = x.transpose(1, 2)  # (6, 3, 4), not contiguous
    np.testing.assert_allclose(sum_last(view).numpy(), view.numpy().sum(-1), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("shape", [(8, 3), (8, 3, 3)])
def test_finite_rows_flags_every_row_with_a_nan_or_an_inf(shape):
    x = torch.randn(*shape, dtype=torch.float64)
    flat = x.view(shape[0], -1)
    flat[1, 0] = float("nan")
    flat[2, -1] = float("inf")
    flat[3, 1] = float("-inf")
    flat[4, 0], flat[4, 1] = float("inf"), float("-inf")  # their sum is NaN, not a cancellation
    flat[5, 0] = 1e300  # large but finite: still finite
    expect = np.isfinite(x.numpy()).reshape(shape[0], -1).all(1)
    np.testing.assert_array_equal(finite_rows(x).numpy(), expect)
    assert expect.tolist() == [True, False, False, False, False, True, True, True]


def test_finite_rows_is_conservative_where_a_finite_row_sum_overflows():
    x = torch.tensor([[1e308, 1e308], [1.0, 2.0]], dtype=torch.float64)
    assert finite_rows(x).tolist() == [False, True]  # documented: such a row counts as a fault


def test_an_empty_batch_gives_empty_results():
    assert finite_rows(torch.zeros(0, 3, 3, dtype=torch.float64)).shape == (0,)
    assert sum_last(torch.zeros(0, 4, dtype=torch.float64)).shape == (0,)


def test_the_ones_cache_made_in_inference_mode_still_serves_autograd():
    n = 23  # a length nothing else uses, so the cache entry is made here
    with torch.inference_mode():
        sum_last(torch.ones(2, n, dtype=torch.float64))
    x = torch.randn(2, n, dtype=torch.float64, requires_grad=True)
    sum_last(x * x).sum().backward()
    torch.testing.assert_close(x.grad, 2 * x.detach())


# ---- the compiled step's small kernels (rknn_torch.ops.solve_small, baddbmm; ekf.spd_factor) --------
def _systems(n: int, B: int = 64, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Non-symmetric systems (condition up to ~1e6), vector and matrix right-hand sides."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    a[: B // 4, 0] *= 1e-6  # a near-singular quarter (a small first row: LU pivots, Cramer does not)
    return (
        a,
        torch.randn(B, n, generator=g, dtype=torch.float64),
        torch.randn(B, n, 3, generator=g, dtype=torch.float64),
    )


@pytest.mark.parametrize("n", [1, 2])
def test_the_closed_form_solve_matches_lapack(n):
    a, bv, bm = _systems(n)
    ref_v = torch.from_numpy(np.linalg.solve(a.numpy(), bv.numpy()[..., None])[..., 0])
    ref_m = torch.from_numpy(np.linalg.solve(a.numpy(), bm.numpy()))
    cond = torch.from_numpy(np.linalg.cond(a.numpy()))
    for got, ref in ((ops.solve_small(a, bv), ref_v), (ops.solve_small(a, bm), ref_m)):
        assert got.shape == ref.shape
        err = (got - ref).abs().flatten(1).amax(1) / ref.abs().flatten(1).amax(1)
        # the forward error bound of any backward-stable solve: a few cond(a)·ε
        assert torch.all(err <= 50 * cond * torch.finfo(torch.float64).eps), err.max()


def test_the_closed_form_solve_of_a_singular_system_is_not_finite_and_larger_n_is_refused():
    a = torch.tensor([[[1.0, 2.0], [2.0, 4.0]]], dtype=torch.float64)
    assert not torch.isfinite(ops.solve_small(a, torch.ones(1, 2, dtype=torch.float64))).all()
    with pytest.raises(ValueError, match="n ≤ 2"):
        ops.solve_small(
            torch.eye(3, dtype=torch.float64).expand(2, 3, 3), torch.ones(2, 3, dtype=torch.float64)
        )


@pytest.mark.parametrize("n", [2, 3])
def test_solve_takes_the_closed_form_only_inside_a_compiled_graph_of_small_systems(n):
    a, bv, _ = _systems(n, B=8)
    compiled = torch.compile(ops.solve, backend="aot_eager", fullgraph=True, dynamic=False)
    torch.testing.assert_close(ops.solve(a, bv), torch.linalg.solve(a, bv), rtol=0, atol=0)  # eager: LAPACK
    expected = ops.solve_small(a, bv) if n <= ops.SMALL_SOLVE else torch.linalg.solve(a, bv)
    torch.testing.assert_close(compiled(a, bv), expected, rtol=0, atol=0)


def test_baddbmm_is_torchs_eagerly_and_the_sum_of_a_product_compiled():
    g = torch.Generator().manual_seed(1)
    c, a, b = (torch.randn(16, 3, k, generator=g, dtype=torch.float64) for k in (2, 3, 2))
    torch.testing.assert_close(ops.baddbmm(c, a, b), torch.baddbmm(c, a, b), rtol=0, atol=0)
    compiled = torch.compile(ops.baddbmm, backend="aot_eager", fullgraph=True, dynamic=False)
    ref = torch.from_numpy(c.numpy() + a.numpy() @ b.numpy())
    torch.testing.assert_close(compiled(c, a, b), ref, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_the_compiled_positive_definiteness_check_agrees_with_cholesky(n):
    from rknn_torch.estimation.ekf import spd_factor

    g = torch.Generator().manual_seed(2)
    m = torch.randn(40, n, n, generator=g, dtype=torch.float64)
    S = m @ m.transpose(1, 2) + 0.1 * torch.eye(n, dtype=torch.float64)  # positive definite
    S[10:20] -= 5.0 * torch.eye(n, dtype=torch.float64)  # many of these indefinite
    S[20:25, 0, 0] = -1.0
    S[25, -1, -1] = float("nan")
    S[26, 0, 0] = float("inf")
    L_eager, ok_eager = spd_factor(S)
    assert L_eager is not None
    ref = torch.tensor(
        [bool(np.all(np.linalg.eigvalsh(s) > 0)) if np.isfinite(s).all() else False for s in S.numpy()]
    )
    assert torch.equal(ok_eager, ref)
    L_c, ok_c = torch.compile(spd_factor, backend="aot_eager", fullgraph=True, dynamic=False)(S)
    assert torch.equal(ok_c, ref)
    assert (L_c is None) == (n <= 2)


def test_a_compiled_sum_last_is_a_left_to_right_sum_the_same_at_every_batch_size():
    x = torch.from_numpy(np.random.default_rng(4).normal(size=(5, 12)) * 10.0 ** np.arange(-6, 6))
    compiled = torch.compile(sum_last, backend="aot_eager", fullgraph=True, dynamic=False)
    chain = x[:, 0].clone()
    for i in range(1, 12):
        chain = chain + x[:, i]
    got = compiled(x)
    torch.testing.assert_close(got, chain, rtol=0, atol=0)
    assert torch.equal(compiled(x[3:4].clone())[0], got[3])
    np.testing.assert_allclose(got.numpy(), x.numpy().sum(-1), rtol=1e-13, atol=1e-13)
