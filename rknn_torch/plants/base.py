"""The plant contract: a stateless, batched continuous-time model ``dx/dt = f(x, u, p)``, ``y = g(x, u)``.

A plant is an ``nn.Module`` without state of its own (paper eqs. 14–18). Everything that
varies per environment is passed in: the state ``x (B, n_x)``, the input ``u (B, n_u)`` and
the physical parameters ``p (B, n_p)``. The class carries the metadata that the rest of the
framework needs — names, units, input bounds, nominal parameters with units, which
parameters may be estimated and within which physical bounds, and the scales the
controller uses to work in O(1) coordinates.

The simulated "real" plant and the RK model are the same class with different parameters
and integration settings (see :mod:`rknn_torch.model` and :mod:`rknn_torch.sim.simulator`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import torch
from torch import nn

from .._checks import check_float, check_shape
from ..autodiff import CompiledJacobians, batched_jacobian, torch_func_f_jac

WRT = ("x", "u", "p")
"""The arguments of ``f`` a sensitivity may be taken with respect to (see :meth:`Plant.f_jac`)."""


@dataclass(frozen=True)
class Signal:
    """Name, unit and description of one state, input, output or parameter."""

    name: str
    unit: str
    description: str = ""


class HeldDynamics:
    """``f(·, u, p)`` with the input and the parameters held: what one RK step, a K-step rollout
    and their sensitivities evaluate at every stage (u and θ are constant over a sampling period
    and over the horizon: eqs. 25, 45–55).

    :meth:`Plant.hold` builds one per call of :meth:`RKModel.step
    <rknn_torch.model.RKModel.step>`, ``step_sensitivity``, ``rollout`` and
    ``rollout_sensitivity``, and per :meth:`PlantSimulator.step
    <rknn_torch.sim.simulator.PlantSimulator.step>` (per substep where the true parameters vary in
    time), so a plant that returns its own subclass computes its parameter-only terms once
    instead of at each of the 4·K stages (the built-in plants do: measured, the three-tank ``f``
    drops from 20 to 8 ops at B = 1, where per-op dispatch sets the cost). This default delegates
    to the plant's :meth:`~Plant.f` and :meth:`~Plant.f_jac`, so it is right for any plant. A plant
    with its own subclass writes its ``f``/``f_jac`` through that class by name, not through
    ``self.hold``: a subclass that changes ``f`` gets this delegating default back (see
    ``__init_subclass__``), and its inherited ``f_jac`` must not call back into ``f`` through it.
    """

    def __init__(self, plant: Plant, u: torch.Tensor, p: torch.Tensor) -> None:
        self.plant, self.u, self.p = plant, u, p

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """``dx/dt (B, n_x)`` at ``x (B, n_x)``."""
        return self.plant.f(x, self.u, self.p)

    def f_jac(
        self, x: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``(f, ∂f/∂x, ∂f/∂wrt | None)`` at ``x`` — :meth:`Plant.f_jac` with u and p held."""
        return self.plant.f_jac(x, self.u, self.p, wrt)


class Plant(nn.Module):
    """Base class of every plant. Subclasses set the class variables and implement ``f`` and ``g``.

    Class variables
        name:            registry key (``three_tank``, ``van_de_vusse``).
        states, inputs, outputs, params:  tuples of :class:`Signal`.
        nominal:         frozen dataclass instance with the nominal parameter values (units in
                         ``params``); field order = parameter order in ``p``.
        estimable:       names of the parameters an estimator may adapt.
        param_bounds:    physical bounds ``{name: (lo, hi)}`` used to clip estimates.
        u_min, u_max:    input bounds, physical units.
        x_min, x_max:    physical state bounds the true plant keeps, per state (an entry ``None``
                         = unbounded); optional: a plant that leaves them out (or sets ``None``)
                         has every state unbounded.
        T_s:             sampling time, in the plant's time unit.
        time_unit:       ``"s"`` or ``"h"``.
        y_offset, y_scale: controller coordinates ``y_s = (y - y_offset) / y_scale``.
        x0:              a steady state (also the default initial state).
        u0:              the input that holds ``x0`` steady.
        output_states:   indices of the measured states when ``g`` is the selection
                         ``y = x[:, output_states]`` (then ``H = ∂g/∂x`` is a constant and
                         :meth:`g_jac` needs no autograd); ``None`` for any other ``g``.
        features:        the RK-NN controller's feature list Ω[n] for this plant
                         (:mod:`rknn_torch.control.features`); ``None`` → :meth:`controller_features`'
                         generic list.
        operating_range: per output, the physical ``(lo, hi)`` set-point range in which a steady
                         state with every input inside its bounds exists (random operating points
                         and staircases of the stress study and of pretraining are drawn in it);
                         ``None`` → ±1 ``y_scale`` around ``y_offset``.

        model_substeps:  RK4 steps per sampling period of the controller's model (the EKF, the
                         estimator and the K-step prediction): the fewest for which one model step
                         is stable — |R(λ T_s / s)| ≤ 1 for every decaying eigenvalue λ of ∂f/∂x,
                         R RK4's stability polynomial — at every corner of the input box over the
                         plant's reachable states (documented and tested per plant).
        prediction_margin: the RK-NN controller's default ``controller.prediction_margin``: None
                         (the paper's unclamped K-step prediction) unless the model diverges for
                         inputs outside the box, as the Van de Vusse reactor's does (0.05).
        retarget_patience: the RK-NN controller's default ``controller.retarget.patience``
                         (:mod:`rknn_torch.control.retarget`): 0 (off) unless the plant's
                         short-horizon objective is known to park off its set-points, as the
                         Van de Vusse reactor's does (3).
        compile_jacobians: the default :meth:`f_jac` compiles its forward-mode ``torch.func``
                         partials once per shape (True, the default) or runs them eagerly
                         (False; 7–8× slower at B = 1, the same values to round-off).

    Optional: ``casadi_rhs(x, u, p, ca)`` — ``f`` as a CasADi expression (``ca`` the casadi
    module), which the do-mpc reference (:mod:`rknn_torch.baselines.dompc`) needs.

    Derivatives: :meth:`f_jac` and :meth:`g_jac` default to ``torch.func`` (correct for any
    ``f``/``g``; ``f_jac`` compiled, about as fast as hand partials after 2–5 s of compiling per
    shape); a plant may override them with hand-written partials, which the RK sensitivities
    (:func:`rknn_torch.integrators.rk_advance_sensitivity`) then use with no compile step. An
    override must agree with the default — ``tests/test_plants.py`` checks every plant against it
    and against finite differences.
    """

    name: ClassVar[str]
    states: ClassVar[tuple[Signal, ...]]
    inputs: ClassVar[tuple[Signal, ...]]
    outputs: ClassVar[tuple[Signal, ...]]
    params: ClassVar[tuple[Signal, ...]]
    nominal: ClassVar[object]
    estimable: ClassVar[tuple[str, ...]]
    param_bounds: ClassVar[dict[str, tuple[float, float]]]
    u_min: ClassVar[tuple[float, ...]]
    u_max: ClassVar[tuple[float, ...]]
    x_min: ClassVar[tuple[float | None, ...]] = None  # type: ignore[assignment]  # see __init_subclass__
    x_max: ClassVar[tuple[float | None, ...]] = None  # type: ignore[assignment]
    T_s: ClassVar[float]
    time_unit: ClassVar[str]
    y_offset: ClassVar[tuple[float, ...]]
    y_scale: ClassVar[tuple[float, ...]]
    x0: ClassVar[tuple[float, ...]]
    u0: ClassVar[tuple[float, ...]]
    output_states: ClassVar[tuple[int, ...] | None] = None
    features: ClassVar[tuple[str, ...] | None] = None
    operating_range: ClassVar[tuple[tuple[float, float], ...] | None] = None
    model_substeps: ClassVar[int] = 1
    prediction_margin: ClassVar[float | None] = None
    retarget_patience: ClassVar[int] = 0
    compile_jacobians: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs) -> None:
        """A subclass that redefines ``f`` (or ``g``) without its own ``f_jac`` (or
        ``output_states``) must not inherit its parent's hand-written partials (or constant H):
        they describe the parent's equations. It falls back to the torch.func default. Likewise a
        subclass that redefines ``f`` or ``f_jac`` without its own ``hold`` gets the delegating
        :class:`HeldDynamics`, not its parent's specialised one. State bounds left out (or
        ``None``) become a ``None`` per state: unbounded, in the form every consumer reads."""
        super().__init_subclass__(**kwargs)
        for attr in ("x_min", "x_max"):
            if getattr(cls, attr) is None and isinstance(getattr(cls, "states", None), tuple | list):
                setattr(cls, attr, (None,) * len(cls.states))
        if "f" in cls.__dict__ and "f_jac" not in cls.__dict__:
            cls.f_jac = Plant.f_jac
        if ("f" in cls.__dict__ or "f_jac" in cls.__dict__) and "hold" not in cls.__dict__:
            cls.hold = Plant.hold
        if "g" in cls.__dict__ and "output_states" not in cls.__dict__:
            cls.output_states = None

    # ---- sizes -----------------------------------------------------------------------------
    @property
    def n_x(self) -> int:
        return len(self.states)

    @property
    def n_u(self) -> int:
        return len(self.inputs)

    @property
    def n_y(self) -> int:
        return len(self.outputs)

    @property
    def n_p(self) -> int:
        return len(self.params)

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.params)

    def controller_features(self) -> tuple[str, ...]:
        """The RK-NN feature list Ω[n]: :attr:`features`, or for a plant without one the
        three-tank pattern for every output, ``y1 … yQ`` then ``de_q e_q d2e_q`` per output (the
        error, its first and second difference: the PID-like information the paper's lists hold)."""
        if self.features is not None:
            return tuple(self.features)
        q = range(1, self.n_y + 1)
        return tuple(f"y{i}" for i in q) + tuple(f for i in q for f in (f"de{i}", f"e{i}", f"d2e{i}"))

    def output_range(self) -> tuple[tuple[float, float], ...]:
        """:attr:`operating_range`, or ±1 ``y_scale`` around ``y_offset`` for a plant without one."""
        if self.operating_range is not None:
            return tuple((float(lo), float(hi)) for lo, hi in self.operating_range)
        return tuple((o - s, o + s) for o, s in zip(self.y_offset, self.y_scale, strict=True))

    # ---- the model -------------------------------------------------------------------------
    def f(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """State derivative ``dx/dt (B, n_x)`` from ``x (B, n_x)``, ``u (B, n_u)``, ``p (B, n_p)``."""
        raise NotImplementedError

    def g(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Measured outputs ``y (B, n_y)`` from ``x (B, n_x)`` and ``u (B, n_u)`` (eq. 17)."""
        raise NotImplementedError

    def f_jac(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``f`` with its partial derivatives — the ingredients of eqs. (32)–(36), (40)–(44), (50)–(55).

        Args:
            x, u, p: as for :meth:`f`.
            wrt: the second derivative returned besides ``∂f/∂x``: ``"u"`` → ``∂f/∂u``,
                ``"p"`` → ``∂f/∂p`` (all parameters), ``"x"`` → none.
        Returns:
            ``(f (B, n_x), ∂f/∂x (B, n_x, n_x), ∂f/∂u (B, n_x, n_u) | ∂f/∂p (B, n_x, n_p) | None)``.

        This default differentiates :meth:`f` by ``torch.func``: forward mode, compiled once per
        shape (:class:`~rknn_torch.autodiff.CompiledJacobians`: as fast as hand partials, 2–5 s
        to compile), or eagerly by reverse mode where compiling cannot serve or
        :attr:`compile_jacobians` is False. The built-in plants override it with their
        hand-derived partials.
        """
        if wrt not in WRT:
            raise ValueError(f"wrt must be one of {WRT}, got {wrt!r}")
        if not self.compile_jacobians:
            return torch_func_f_jac(self.f, x, u, p, wrt)
        jac = self.__dict__.get("_compiled_jacobians")
        if jac is None:  # per instance (a cycle through self.f: freed with the plant)
            jac = self.__dict__["_compiled_jacobians"] = CompiledJacobians(self.f)
        return jac(x, u, p, wrt)

    def __getstate__(self) -> dict:
        """Pickling and ``copy.deepcopy`` leave the compiled partials out (a copy compiles anew)."""
        state = self.__dict__.copy()
        state.pop("_compiled_jacobians", None)
        return state

    def hold(self, u: torch.Tensor, p: torch.Tensor) -> HeldDynamics:
        """``f`` with ``u (B, n_u)`` and ``p (B, n_p)`` held, for the many stage evaluations of one
        step or rollout (see :class:`HeldDynamics`; a plant may return a faster subclass)."""
        return HeldDynamics(self, u, p)

    def g_jac(
        self, x: torch.Tensor, u: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``(y (B, n_y), H = ∂g/∂x (B, n_y, n_x), ∂g/∂u (B, n_y, n_u) | None)`` — eq. (30).

        With ``output_states`` set, H is the constant selection matrix (no autograd) and ``∂g/∂u``
        is ``None``; otherwise ``torch.func`` differentiates ``g`` and ``∂g/∂u`` is a tensor (zeros
        where ``g`` does not depend on ``u``).
        """
        if self.output_states is not None:
            nx = x.shape[1]
            rows = tuple(tuple(float(i == j) for j in range(nx)) for i in self.output_states)
            return self.g(x, u), self.as_tensor(rows, x).expand(x.shape[0], -1, -1), None
        nx = x.shape[1]
        jac, y = batched_jacobian(lambda z: self.g(z[:, :nx], z[:, nx:]), torch.cat([x, u], dim=1))
        return y, jac[:, :, :nx], jac[:, :, nx:]

    def forward(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Checked ``f``: validates shapes and dtypes, then returns ``dx/dt (B, n_x)``."""
        self.check_inputs(x, u, p)
        return self.f(x, u, p)

    def check_inputs(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor | None = None) -> None:
        """Raise a clear error unless ``x, u, p`` have the plant's shapes, one batch and a float dtype."""
        check_shape("x", x, ("B", self.n_x))
        check_shape("u", u, (x.shape[0], self.n_u))
        check_float("x", x)
        if u.dtype != x.dtype:
            raise TypeError(f"u: expected dtype {x.dtype} (same as x), got {u.dtype}")
        if p is not None:
            check_shape("p", p, (x.shape[0], self.n_p))
            if p.dtype != x.dtype:
                raise TypeError(f"p: expected dtype {x.dtype} (same as x), got {p.dtype}")

    # ---- parameters ------------------------------------------------------------------------
    def nominal_params(
        self, batch: int = 1, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
    ) -> torch.Tensor:
        """Nominal parameters repeated over the batch: ``(batch, n_p)``."""
        vals = [getattr(self.nominal, fl.name) for fl in fields(self.nominal)]
        return torch.tensor(vals, dtype=dtype, device=device).expand(batch, -1).clone()

    def param_index(self, names: str | tuple[str, ...] | list[str]) -> list[int]:
        """Indices of the named parameters in ``p``; raises on an unknown name."""
        if isinstance(names, str):
            names = [names]
        idx = []
        for n in names:
            if n not in self.param_names:
                raise ValueError(
                    f"plant {self.name!r} has no parameter {n!r}; parameters: {list(self.param_names)}"
                )
            idx.append(self.param_names.index(n))
        return idx

    def input_index(self, names: str | tuple[str, ...] | list[str]) -> list[int]:
        """Indices of the named inputs in ``u``; raises on an unknown name."""
        if isinstance(names, str):
            names = [names]
        inputs = [sig.name for sig in self.inputs]
        for n in names:
            if n not in inputs:
                raise ValueError(f"plant {self.name!r} has no input {n!r}; inputs: {inputs}")
        return [inputs.index(n) for n in names]

    def check_estimable(self, names: tuple[str, ...] | list[str]) -> None:
        """Raise unless every name is one of the plant's estimable parameters."""
        for n in names:
            if n not in self.estimable:
                raise ValueError(
                    f"parameter {n!r} of plant {self.name!r} is not estimable; "
                    f"estimable: {list(self.estimable)}"
                )

    # ---- bounds and scales -----------------------------------------------------------------
    def as_tensor(self, vals: tuple, like: torch.Tensor) -> torch.Tensor:
        """A constant (a tuple: bounds and scales; nested tuples: a matrix) as a tensor of ``like``'s
        dtype and device.

        Cached per (values, dtype, device): the loop asks for the same few constants every step,
        and building a tensor from a tuple costs more than the arithmetic at B = 1. The result
        is shared — treat it as read-only.
        """
        key = (vals, like.dtype, like.device)
        cache = self.__dict__.setdefault("_const_cache", {})
        t = cache.get(key)
        if t is None:
            if torch.compiler.is_compiling():  # a traced (fake) tensor must not outlive the trace
                return torch.tensor(vals, dtype=like.dtype, device=like.device)
            with torch.inference_mode(False):  # a normal tensor even if first asked for in inference mode
                t = cache[key] = torch.tensor(vals, dtype=like.dtype, device=like.device)
        return t

    def u_bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(u_min, u_max)`` as ``(n_u,)`` tensors of ``like``'s dtype and device."""
        return self.as_tensor(self.u_min, like), self.as_tensor(self.u_max, like)

    def clip_u(self, u: torch.Tensor) -> torch.Tensor:
        """Clip a physical input ``(…, n_u)`` to the input bounds (eq. 15–16)."""
        lo, hi = self.u_bounds(u)
        return torch.maximum(torch.minimum(u, hi), lo)

    def clip_x(self, x: torch.Tensor) -> torch.Tensor:
        """Keep a physical state inside the plant's physical bounds (e.g. levels ≥ 0)."""
        lo = tuple((-torch.inf if v is None else v) for v in self.x_min)
        hi = tuple((torch.inf if v is None else v) for v in self.x_max)
        return torch.maximum(torch.minimum(x, self.as_tensor(hi, x)), self.as_tensor(lo, x))

    def scale_u(self, u: torch.Tensor) -> torch.Tensor:
        """Physical input → controller coordinates in [0, 1] by the bounds."""
        lo, hi = self.u_bounds(u)
        return (u - lo) / (hi - lo)

    def unscale_u(self, u_s: torch.Tensor) -> torch.Tensor:
        """Controller coordinates → physical input (inverse of :meth:`scale_u`)."""
        lo, hi = self.u_bounds(u_s)
        return lo + u_s * (hi - lo)

    def scale_y(self, y: torch.Tensor) -> torch.Tensor:
        """Physical output → controller coordinates ``(y - y_offset) / y_scale``."""
        return (y - self.as_tensor(self.y_offset, y)) / self.as_tensor(self.y_scale, y)

    def unscale_y(self, y_s: torch.Tensor) -> torch.Tensor:
        """Controller coordinates → physical output."""
        return self.as_tensor(self.y_offset, y_s) + y_s * self.as_tensor(self.y_scale, y_s)

    def steady_state(
        self, batch: int = 1, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The documented steady state ``(x0 (batch, n_x), u0 (batch, n_u))``."""
        x0 = torch.tensor(self.x0, dtype=dtype, device=device).expand(batch, -1).clone()
        u0 = torch.tensor(self.u0, dtype=dtype, device=device).expand(batch, -1).clone()
        return x0, u0

    def describe(self) -> str:
        """A one-paragraph summary with names and units."""

        def fmt(sig):
            return ", ".join(f"{s.name} [{s.unit}]" for s in sig)

        return (
            f"{self.name}: states {fmt(self.states)}; inputs {fmt(self.inputs)}; "
            f"outputs {fmt(self.outputs)}; T_s = {self.T_s} {self.time_unit}"
        )
