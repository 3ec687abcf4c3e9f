"""The reductions of rknn_torch.ops against numpy's sum and isfinite."""

from __future__ import annotations

import numpy as np
import pytest
import torch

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
