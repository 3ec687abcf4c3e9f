"""Per-environment Jacobians of batch-wise independent maps by ``torch.func``.

If environment b's output depends only on environment b's inputs, the Jacobian of the
batch-summed output with respect to the whole batched input is exactly the stack of
per-environment Jacobians,

    ∂(Σ_b F(a)_b)_i / ∂a_{b',j} = ∂F(a)_{b',i} / ∂a_{b',j},

so one reverse-mode ``jacrev`` over ``dim(output)`` cotangents serves all B environments at
once — no ``vmap`` of single-environment code, whose per-call overhead dominates at small sizes
(measured: ~10 % faster than ``vmap(jacrev)``).

This is the generic path: the ``derivatives="autograd"`` reference of the RK sensitivities, the
``jacobian="full"`` reference of the LM step, and the eager form of the default derivative of a
plant that brings no analytic ``f_jac`` (:class:`~rknn_torch.plants.base.Plant`), whose default
is the compiled forward-mode graph of :class:`CompiledJacobians`.
"""

from __future__ import annotations

import types
import warnings
from collections.abc import Callable

import torch
from torch.func import jacrev


def batched_jacobian(
    fn: Callable[[torch.Tensor], torch.Tensor], arg: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-environment Jacobian of a batch-wise independent ``fn``.

    Args:
        fn: maps ``arg (B, *in)`` to ``out (B, *out)``, environment by environment.
        arg: the point ``(B, *in)``.
    Returns:
        ``(jac (B, *out, *in), out (B, *out))``.
    """

    def summed(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = fn(a)
        return out.sum(0), out

    jac, out = jacrev(summed, has_aux=True)(arg)  # jac: (*out, B, *in)
    n_out = out.dim() - 1
    return jac.movedim(n_out, 0), out


METHODS = ("analytic", "autograd")
"""How derivatives are computed: the hand-derived recursions, or ``torch.func`` (the reference)."""


def check_method(method: str) -> None:
    """Raise ``ValueError`` naming the choices unless ``method`` is one of :data:`METHODS`."""
    if method not in METHODS:
        raise ValueError(f"derivatives must be one of {METHODS}, got {method!r}")


# ---- the generic ∂f of a plant without hand partials ------------------------------------------
def torch_func_f_jac(
    f: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    x: torch.Tensor,
    u: torch.Tensor,
    p: torch.Tensor,
    wrt: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(f, ∂f/∂x, ∂f/∂u | ∂f/∂p | None)`` of ``f(x, u, p)`` by reverse mode
    (:func:`batched_jacobian` over the concatenated arguments): the eager path, and the
    reference of :class:`CompiledJacobians`."""
    nx, nu = x.shape[1], u.shape[1]

    def fn(z: torch.Tensor) -> torch.Tensor:
        return f(z[:, :nx], z[:, nx : nx + nu], z[:, nx + nu :])

    jac, out = batched_jacobian(fn, torch.cat([x, u, p], dim=1))
    other = {"x": None, "u": jac[:, :, nx : nx + nu], "p": jac[:, :, nx + nu :]}[wrt]
    return out, jac[:, :, :nx], other


def forward_f_jac(
    f: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    x: torch.Tensor,
    u: torch.Tensor,
    p: torch.Tensor,
    wrt: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The same by forward mode: one ``jvp`` per column of [x | u or p], vmapped over the
    identity — what :class:`CompiledJacobians` compiles (few inputs: n_x + n_u columns)."""
    nx = x.shape[1]
    z = x if wrt == "x" else torch.cat([x, u if wrt == "u" else p], dim=1)
    n = z.shape[1]

    def fn(zz: torch.Tensor) -> torch.Tensor:
        if wrt == "u":
            return f(zz[:, :nx], zz[:, nx:], p)
        if wrt == "p":
            return f(zz[:, :nx], u, zz[:, nx:])
        return f(zz, u, p)

    eye = torch.eye(n, dtype=z.dtype, device=z.device).unsqueeze(1).expand(n, z.shape[0], n)
    out, cols = torch.func.vmap(lambda t: torch.func.jvp(fn, (z,), (t,)), out_dims=(None, 0))(eye)
    jac = cols.permute(1, 2, 0)  # (B, n_x, n)
    return out, jac[:, :, :nx], (None if wrt == "x" else jac[:, :, nx:])


class CompiledJacobians:
    """Forward-mode partials of one plant's ``f``, compiled by ``torch.compile`` — the default
    ``f_jac`` of a plant that brings no hand-derived partials
    (:meth:`rknn_torch.plants.base.Plant.f_jac`).

    Why: eager ``torch.func`` is op-dispatch bound — measured on the CSTR at B = 1, 1.2 ms per
    ``f_jac`` against 0.16 ms for its hand partials — while the compiled forward-mode graph
    (one fused kernel) took 0.08 ms at B = 1, 0.39 ms at B = 1 024 (hand 0.49) and 5.6 ms at
    B = 16 384 (hand 5.3), within 1e-13 of them (``scripts/bench_autodiff.py``). Each
    (wrt, shapes, dtype, device) compiles once per plant instance, 2–5 s on a CPU, with static
    shapes (a run's shapes do not change); each key gets its own code object, so Dynamo's
    per-function recompile limit never falls back silently. The ``f`` it returns is the compiled
    graph's, within a few ulps of the eager ``f`` but not always bit for bit: inductor's
    vectorised ``sqrt`` rounded differently from the eager kernel by an ulp, in float32 on an
    AVX2 CPU and in float64 for a plant's ``k·sqrt(h)`` (``tests/test_plants.py`` allows 4 ulps
    for this default; hand partials must give ``f`` exactly). Returning the eager ``f`` instead
    would cost one more evaluation of ``f`` per call, about as much as the compiled graph
    itself at B = 1 (measured on the quadruple tank: 180 against 204 µs), for a difference the
    LM's gain ratio already meets at rest as round-off.

    It runs eagerly (:func:`torch_func_f_jac`, the earlier default, bit for bit) where a compiled
    graph cannot serve: an argument that requires grad or is wrapped by a ``torch.func``
    transform, inside an enclosing ``torch.compile``, and — for the rest of the plant instance's
    life, after one warning naming the reason — where compiling fails (for example an ``f`` with
    data-dependent Python control flow, which ``fullgraph=True`` refuses rather than baking in one
    branch, or one that reads numpy-backed globals). ``Plant.compile_jacobians = False`` turns it
    off for a plant.
    """

    def __init__(self, f: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]) -> None:
        self.f = f
        self.compiled: dict[tuple, Callable | None] = {}
        self.failures: dict[tuple, str] = {}
        self.disabled = False  # after a failure: what fails for one shape fails for the others

    @staticmethod
    def eager_only(*args: torch.Tensor) -> bool:
        """True where a compiled graph cannot serve these arguments (grad, a transform, tracing)."""
        if torch.compiler.is_compiling():
            return True
        is_wrapped = torch._C._functorch.is_functorch_wrapped_tensor
        return any(a.requires_grad or is_wrapped(a) for a in args)

    def __call__(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, wrt: str
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        if self.disabled or self.eager_only(x, u, p):
            return torch_func_f_jac(self.f, x, u, p, wrt)
        key = (wrt, tuple(x.shape), tuple(u.shape), tuple(p.shape), x.dtype, x.device)
        fn = self.compiled.get(key, False)
        if fn is False:
            # one eager call first: whatever f caches lazily (constants per dtype and device) is
            # then a real tensor, not one of the trace's placeholders
            self.f(x, u, p)
            fn = self.compiled[key] = self._build(wrt, len(self.compiled))
        if fn is not None:
            try:
                return fn(x, u, p)
            except Exception as err:  # noqa: BLE001 - any compile error: fall back, say why once
                self._fail(key, err)
        return torch_func_f_jac(self.f, x, u, p, wrt)

    def _build(self, wrt: str, k: int) -> Callable:
        f = self.f

        def f_jac(x: torch.Tensor, u: torch.Tensor, p: torch.Tensor):
            return forward_f_jac(f, x, u, p, wrt)

        # a fresh code object per key: Dynamo's recompile limit counts per code object
        fresh = types.FunctionType(
            f_jac.__code__.replace(co_name=f"f_jac_{k}"), f_jac.__globals__, None, None, f_jac.__closure__
        )
        return torch.compile(fresh, fullgraph=True, dynamic=False)

    def _fail(self, key: tuple, err: Exception) -> None:
        self.compiled[key] = None
        self.disabled = True
        reason = f"{type(err).__name__}: {str(err).splitlines()[0][:200] if str(err) else ''}"
        self.failures[key] = reason
        warnings.warn(
            f"f_jac: the compiled torch.func partials failed for {key[0]!r} at shapes {key[1:4]} "
            f"({reason}); this plant uses eager torch.func from now on (slower, the same values)",
            RuntimeWarning,
            stacklevel=3,
        )
