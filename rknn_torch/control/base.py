"""What every controller of this package shares around its control law.

A step of :class:`ControllerBase` (physical units at the boundary, the controller's scaled
coordinates inside — u ∈ [0, 1] by its bounds, y by the plant's ``y_offset``/``y_scale``):

    1. take the reading y[n] and, if given, the input really applied over the last period;
    2. the reference window r[n..n+K] (held at r[n] unless ``controller.preview``), scaled;
    3. observe: RK-EKF and parameter estimator (:class:`~rknn_torch.estimation.Observer`), unless
       the controller reads the true state or the raw reading;
    4. the control law of the subclass (:meth:`ControllerBase._law`) proposes u*[n] ∈ [0, 1];
    5. guard: an environment whose u* (or new weights) is non-finite gets u*[n−1] again, counted
       in ``nonfinite_steps``; the step's :class:`~.protocol.StepInfo` is kept in ``info``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from .._checks import as_names, check_shape
from ..clock import clock
from ..compile_options import compile_graph, fresh_method, warn_compile_failed
from ..config import ConfigError, RKNNConfig, model_substeps, resolve_dtype
from ..estimation.observer import Observer, load_attrs
from ..model import RKModel
from ..ops import finite_rows
from ..plants import Plant, make_plant
from .protocol import Reference, StepInfo


def as_batch(name: str, v, width: int, batch: int, like: torch.Tensor) -> torch.Tensor:
    """``v`` (tensor, array or sequence) as a ``(batch, width)`` tensor of ``like``'s dtype and device;
    a 1-D ``(width,)`` value is broadcast over the batch. ``TypeError`` naming ``name`` for a value
    that is not numbers (None, a string)."""
    t = _numbers(name, v, like)
    if t.dim() == 1:
        check_shape(name, t, (width,))
        return t.unsqueeze(0).expand(batch, width)
    check_shape(name, t, (batch, width))
    return t


def reference_window(
    r: Reference, n: int, T_s: float, batch: int, n_y: int, length: int, like: torch.Tensor
) -> torch.Tensor:
    """r[n..n+length−1] as ``(batch, length, n_y)`` from any :data:`~.protocol.Reference` form."""
    if callable(r):
        t = torch.arange(n, n + length, dtype=like.dtype, device=like.device) * T_s
        r = _numbers("reference: the callable's value", r(t), like)
        if r.dim() == 2:  # (H, Q): the same reference for every environment
            r = r.unsqueeze(0)
        if r.dim() != 3 or r.shape[1] != length:  # not padded as a short window: a wrong callable
            raise ValueError(
                f"reference: a callable must return (H, Q) or (B, H, Q) for its H = {length} times "
                f"t (H,), with Q = {n_y}; got {tuple(r.shape)}"
            )
    r = _numbers("reference", r, like)
    if r.dim() == 1:
        r = r.reshape(1, 1, -1)
    elif r.dim() == 2:
        r = r.unsqueeze(1)  # (B, Q): a set-point per environment, held
    if r.dim() != 3 or r.shape[0] not in (1, batch) or r.shape[2] != n_y or r.shape[1] < 1:
        raise ValueError(
            f"reference: expected (Q,), (B, Q) or (B, H, Q) with B = {batch}, Q = {n_y}, got {tuple(r.shape)}"
        )
    if r.shape[1] >= length:
        r = r[:, :length]
    else:  # a shorter window: the last value is held over the rest of the horizon
        r = torch.cat([r, r[:, -1:].expand(-1, length - r.shape[1], -1)], dim=1)
    return r if r.shape[0] == batch else r.expand(batch, -1, -1)


def _numbers(name: str, v, like: torch.Tensor) -> torch.Tensor:
    """``torch.as_tensor(v)`` in ``like``'s dtype and device, or ``TypeError`` naming ``name``."""
    try:
        return torch.as_tensor(v, dtype=like.dtype, device=like.device)
    except (TypeError, ValueError, RuntimeError) as err:
        raise TypeError(
            f"{name}: expected numbers (a tensor, an array or a sequence), got {type(v).__name__} ({err})"
        ) from None


@dataclass
class StepContext:
    """What the control law of step n works from.

    Attributes:
        y: the reading y[n] ``(B, Q)``; r: the reference as given (:data:`~.protocol.Reference`;
        None in a compiled step);
        r_s: r[n..n+K] scaled ``(B, K+1, Q)`` (held at r[n] unless ``controller.preview``);
        u_prev_phys: u*[n−1] ``(B, R)``; x_hat: x̃[n] ``(B, n_x)`` (the true state for a
        ``needs_state`` controller, None without an observer); reading_ok: ``(B,)`` y[n] finite;
        meas_used: ``(B,)`` the EKF corrected with y[n] (False: missing, non-finite or gated);
        first: n = 0.
    """

    y: torch.Tensor
    r: Reference | None
    r_s: torch.Tensor
    u_prev_phys: torch.Tensor
    x_hat: torch.Tensor | None
    reading_ok: torch.Tensor
    meas_used: torch.Tensor
    first: bool = False


@dataclass
class LawOutput:
    """A control law's proposal (scaled): ``u`` = u*[n] ∈ [0, 1] ``(B, R)``, ``u_nn`` the law's own
    output, ``du`` its correction, ``F`` the objective, ``theta`` the new weights, ``caught``
    non-finite values the law caught itself (counted), ``mu`` the LM damping, times (ms)."""

    u: torch.Tensor
    u_nn: torch.Tensor
    du: torch.Tensor
    F: torch.Tensor | None = None
    theta: torch.Tensor | None = None
    caught: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    times: dict[str, float] = field(default_factory=dict)


class ControllerBase:
    """Observer, reference window, guard and bookkeeping around a control law (module docstring).

    Args:
        plant: plant name or instance.
        config: controller (horizon K, preview, λ, κ), EKF, estimator and model settings.
        batch: B; x0, u0: the operating point (physical; default the documented steady state):
            where :meth:`reset` starts and what the relative EKF covariances scale with.
        noise_std: the expected measurement noise σ per output (sets the EKF's R where
            ``config.ekf.r_std`` is None); estimate: parameters to estimate online where
            ``config.estimator.params`` is None.
        observe: run the RK-EKF and the estimator (False: the law reads the raw y, or the true
            state when ``needs_state``).
        dtype, device: numerics.
    """

    needs_state = False
    name = "controller"
    not_compilable_because: ClassVar[str] = ""
    """Why :meth:`compile` cannot serve this controller (a law that calls outside torch); empty: it can."""
    inference_mode: bool = True
    """Run the eager step under ``torch.inference_mode()``: no autograd bookkeeping on any op
    (measured: the Table 3 total 1.1–1.3× lower at B = 1, docs/performance.md), the same numbers
    bit for bit. The state the step leaves (``theta``, ``x_hat``, …) is then made of inference
    tensors: read them, replace them (``ctrl.theta = new``), save and load them (``state_dict``
    clones into normal tensors), but an in-place edit outside the mode (``ctrl.theta[0, 3] = 0``)
    is torch's ``RuntimeError``; set False (per instance) for normal tensors and the step as it
    was. A compiled step (:meth:`compile`) never uses it: its graph's inputs stay normal tensors."""

    def __init__(
        self,
        plant: str | Plant,
        config: RKNNConfig | None = None,
        *,
        batch: int = 1,
        x0: torch.Tensor | Sequence[float] | None = None,
        u0: torch.Tensor | Sequence[float] | None = None,
        noise_std: Sequence[float] | None = None,
        estimate: Sequence[str] = (),
        observe: bool = True,
        dtype: str | torch.dtype = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        self.plant = pl = make_plant(plant) if isinstance(plant, str) else plant
        estimate = as_names(estimate)
        self.config = cfg = config if config is not None else RKNNConfig()
        cfg.validate(pl)
        if int(batch) < 1:
            raise ConfigError(f"batch: must be ≥ 1, got {batch}")
        self.batch = B = int(batch)
        self.dtype = dt = resolve_dtype(dtype)
        self.device = dev = torch.device(device)
        like = torch.empty(0, dtype=dt, device=dev)
        xs, us = pl.steady_state(B, dt, dev)
        self.x_ref = xs if x0 is None else as_batch("x0", x0, pl.n_x, B, like)
        self.u_ref = us if u0 is None else as_batch("u0", u0, pl.n_u, B, like)
        model_plant = pl
        if cfg.ekf.disturbance == "output":  # offset-free: y = g(x) + d, d estimated with x
            from ..estimation.disturbance import OutputDisturbance

            model_plant = OutputDisturbance(pl)
        self.model = RKModel(model_plant, tableau=cfg.model.tableau, substeps=model_substeps(cfg.model, pl))
        self._span = pl.as_tensor(pl.u_max, like) - pl.as_tensor(pl.u_min, like)  # physical per scaled u
        self.observer: Observer | None = None
        if observe:
            self.observer = Observer(
                self.model,
                cfg.ekf,
                cfg.estimator,
                self.x_ref,
                batch=B,
                dtype=dt,
                device=dev,
                derivatives=cfg.model.derivatives,
                noise_std=noise_std,
                estimate=estimate,
            )
        self.estimated: tuple[str, ...] = self.observer.estimated if self.observer is not None else ()
        self.info: StepInfo | None = None
        self._compiled_core: Callable | None = None  # compile()

    @property
    def compilable(self) -> bool:
        """Whether :meth:`compile` can serve this controller (:attr:`not_compilable_because` empty)."""
        return not self.not_compilable_because

    @property
    def lookahead(self) -> int:
        """Steps of reference beyond the current one that :meth:`step` reads (the horizon K)."""
        return self.config.controller.horizon

    # ---- the step interface ------------------------------------------------------------------
    def reset(self, x0: torch.Tensor | None = None, u0: torch.Tensor | None = None) -> None:
        """Start over: belief x̂[0] = ``x0 (B, n_x)``, previous input u[−1] = ``u0 (B, n_u)``
        (physical; default the operating point), the law's own state, counters 0."""
        pl, B = self.plant, self.batch
        x0 = self.x_ref if x0 is None else as_batch("x0", x0, pl.n_x, B, self.x_ref)
        u0 = self.u_ref if u0 is None else as_batch("u0", u0, pl.n_u, B, self.x_ref)
        if self.observer is not None:
            if self.model.plant is not pl:  # the disturbance states start at 0
                x0 = torch.cat([x0, torch.zeros(B, pl.n_y, dtype=x0.dtype, device=x0.device)], dim=1)
            self.observer.reset(x0)
        self.u_prev = pl.scale_u(u0)  # u*[n−1] applied, scaled
        zeros = torch.zeros(B, dtype=torch.long, device=self.device)
        self.nonfinite, self.meas_faults, self.ref_faults = zeros.clone(), zeros.clone(), zeros.clone()
        self.n = 0
        self.info = None
        self._reset_law()

    def step(
        self,
        y: torch.Tensor,
        r: Reference,
        *,
        u_applied: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One sampling step: ``u[n]`` (physical, ``(B, n_u)``; ``(n_u,)`` for a 1-D ``y``).

        Args:
            y: the reading y[n], ``(B, n_y)`` or ``(n_y,)`` for B = 1 (NaN/Inf = missing).
            r: the reference (:data:`~.protocol.Reference`): a set-point, a window r[n..] or a
                callable of time.
            u_applied: what the actuators really applied over the last period ``(B, n_u)``, when it
                differs from the last returned u (an actuator fault, a readback). A row with a
                NaN/Inf entry is a failed readback: the last returned u stands for it, counted in
                ``measurement_faults``.
            state: the true state x[n] ``(B, n_x)``, read only by ``needs_state`` controllers.
        """
        pl, cc = self.plant, self.config.controller
        t0 = clock()
        y = _numbers("y", y, self.x_ref)
        flat = y.dim() == 1
        if flat and self.batch != 1:  # one reading cannot stand for B environments' readings
            raise ValueError(
                f"y: a 1-D reading (n_y,) is for a controller of one environment; this one has "
                f"batch={self.batch}: pass y as (B, n_y) = ({self.batch}, {pl.n_y})"
            )
        y = as_batch("y", y, pl.n_y, self.batch, self.x_ref)
        K, n = cc.horizon, self.n
        r_s = pl.scale_y(reference_window(r, n, pl.T_s, self.batch, pl.n_y, K + 1, self.x_ref))
        if u_applied is not None:
            u_read = pl.scale_u(as_batch("u_applied", u_applied, pl.n_u, self.batch, self.x_ref))
            read_ok = finite_rows(u_read)  # a failed readback: the last returned u stands for it
            self.meas_faults += (~read_ok).long()
            self.u_prev = torch.where(read_ok.unsqueeze(-1), u_read, self.u_prev)
        if not cc.preview:  # the controller knows only the current set-point
            r_s = r_s[:, :1].expand(-1, K + 1, -1)
        if self.observer is None and self.needs_state:
            if state is None:
                raise ValueError(f"{self.name}: step() needs the true state (state=x[n], (B, n_x))")
            state = as_batch("state", state, pl.n_x, self.batch, self.x_ref)
        else:
            state = None  # only a needs_state controller without an observer reads it
        args = (y, r_s, state, n == 0)
        if self._compiled_core is None:
            with torch.inference_mode() if self.inference_mode else contextlib.nullcontext():
                u_star, x_hat, out, times = self._core(*args, r=r)
        elif n == 0:  # eager, but its state feeds the graph: normal tensors
            u_star, x_hat, out, times = self._core(*args, r=r)
        else:
            try:
                u_star, x_hat, out, times = self._compiled_core(*args)
            except Exception as err:  # noqa: BLE001 - any compile failure: step eagerly, say so once
                self._compiled_core = None
                warn_compile_failed(self.name, err, "stepping eagerly")
                u_star, x_hat, out, times = self._core(*args, r=r)
        self.n += 1
        u_phys = pl.unscale_u(u_star)
        times = {**times, **out.times}
        times["misc"] = max(0.0, (clock() - t0) * 1e3 - sum(times.values()))
        self.info = StepInfo(
            u=u_phys,
            u_nn=pl.unscale_u(out.u_nn),
            du=out.du * self._span,
            x_hat=x_hat if x_hat is None or x_hat.shape[1] == pl.n_x else x_hat[:, : pl.n_x],
            p_hat=self.observer.p_hat if self.observer is not None else None,
            F=out.F,
            mu=out.mu,
            theta=getattr(self, "theta", None),
            times=times,
        )
        return u_phys[0] if flat else u_phys

    def _core(
        self,
        y: torch.Tensor,
        r_s: torch.Tensor,
        state: torch.Tensor | None,
        first: bool,
        r: Reference | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, LawOutput, dict[str, float]]:
        """Steps 3–5 of the module docstring on tensors only — what :meth:`compile` compiles:
        observe, the law, the guard; returns u*[n] (scaled), x̃[n], the law's output and the
        observer's times. ``first``: n = 0 (the one Python value the step depends on). The
        reference as given, ``r``, is not passed to the compiled core (a window that shrinks
        along a run would recompile it every step): a compiled law reads ``r_s``."""
        u_prev_phys = self.plant.unscale_u(self.u_prev)
        reading_ok = finite_rows(y)
        self.meas_faults += (~reading_ok).long()
        times = {"ekf": 0.0, "estimator": 0.0}
        if self.observer is not None:
            x_hat, times = self.observer.observe(y, u_prev_phys, first)
            meas_used = self.observer.measurement_used
        else:
            x_hat = state
            meas_used = torch.ones(self.batch, dtype=torch.bool, device=self.device)
        r_s = self._fill_reference(r_s, y, x_hat, u_prev_phys)
        out = self._law(StepContext(y, r, r_s, u_prev_phys, x_hat, reading_ok, meas_used, first))
        # step 9's guard: a non-finite u* (or Θ) keeps u*[n−1] (and the previous weights)
        ok = finite_rows(out.u)
        if out.theta is not None:
            ok = ok & finite_rows(out.theta)
        bad = ~ok if out.caught is None else ~ok | out.caught
        self.nonfinite += bad.long()
        # the held u*[n−1] into the box too: after ``u_applied`` it is what the actuators reported,
        # which may lie outside the bounds; the returned input never does
        u_star = torch.where(ok.unsqueeze(-1), out.u, self.u_prev.clamp(0.0, 1.0))
        self._accept(ok, out)
        self.u_prev = u_star
        return u_star, x_hat, out, times

    def _fill_reference(
        self, r_s: torch.Tensor, y: torch.Tensor, x_hat: torch.Tensor | None, u_prev_phys: torch.Tensor
    ) -> torch.Tensor:
        """``r_s (B, K+1, Q)`` with its non-finite entries filled, counted in ``reference_faults``
        per environment: a NaN or Inf set-point is bad input the step cannot refuse without
        reading the reference back from the device, which it never does. An entry of r[n+k] is
        held at r[n], and a non-finite r[n] at the output the loop is at (ŷ[n] = g(x̃[n]); the
        reading without an observer), so that the law holds where it is instead of letting NaN
        into its error history (which would restart the network after
        ``lm.nonfinite_patience`` steps). A finite window is returned unchanged, bit for bit."""
        here = y if x_hat is None else self.model.plant.g(x_hat, u_prev_phys)
        fin = torch.isfinite(r_s)
        r0 = torch.where(fin[:, 0], r_s[:, 0], self.plant.scale_y(here))
        self.ref_faults += fin.logical_not().any(dim=2).any(dim=1)
        return torch.where(fin, r_s, r0.unsqueeze(1))

    def compile(self, **options: Any) -> ControllerBase:
        """Compile :meth:`_core` — observer, law and guard, one graph (``fullgraph=True``: a graph
        break is an error, not a silent slow path) — with ``torch.compile(**options)``; returns
        self. The step's Python prelude (argument checks, the reference window) and bookkeeping
        stay eager, and so does step 0 (one step: not worth a graph of its own); the
        per-operation times of a compiled step come out 0, the whole step in ``misc``
        (docs/performance.md). Compiling costs tens of seconds per batch size and dtype the first
        time; torch's on-disk caches make a second process cheaper. Inductor rewrites the step's
        small matrix products as fused kernels (:mod:`rknn_torch.compile_options`; ``options=``
        overrides). Should compiling fail (a plant whose code does not trace), the step warns
        once and runs eagerly.

        The compiled step is not bit-identical to the eager one: inductor fuses and reorders
        floating-point operations (``tests/test_compiled_step.py`` holds u, x̃, θ̂, Θ and F to a
        relative 1e-9 of the eager step's over 25 steps). Each instance compiles its own graph
        (:func:`~rknn_torch.compile_options.fresh_method`); ``ValueError`` for a controller
        whose law cannot be compiled (:attr:`compilable`)."""
        if not self.compilable:
            raise ValueError(
                f"{self.name}: this controller's step cannot be compiled ({self.not_compilable_because})"
            )
        self._compiled_core = compile_graph(fresh_method(self, "_core"), self.device, **options)
        return self

    # ---- what a subclass provides --------------------------------------------------------------
    def _reset_law(self) -> None:
        """Reset the law's own state (called by :meth:`reset`)."""

    def _law(self, ctx: StepContext) -> LawOutput:  # pragma: no cover - abstract
        raise NotImplementedError

    def _accept(self, ok: torch.Tensor, out: LawOutput) -> None:
        """Keep the law's new state where the guard passed (``ok (B,)``)."""

    # ---- bookkeeping -------------------------------------------------------------------------
    @property
    def p_hat(self) -> torch.Tensor | None:
        """θ̂[n], the full parameter vector of the model ``(B, n_p)`` (None without an observer)."""
        return self.observer.p_hat if self.observer is not None else None

    @property
    def x_hat(self) -> torch.Tensor | None:
        """x̃[n], the EKF's current belief of the plant's state ``(B, n_x)`` (None without an observer)."""
        return self.observer.ekf.x[:, : self.plant.n_x] if self.observer is not None else None

    @property
    def d_hat(self) -> torch.Tensor | None:
        """The estimated output disturbance ``(B, n_y)`` (``ekf.disturbance="output"``), else None."""
        if self.observer is None or self.model.plant is self.plant:
            return None
        return self.observer.ekf.x[:, self.plant.n_x :]

    def counters(self) -> dict[str, torch.Tensor]:
        """Per-environment fault and event counters ``(B,)``."""
        out = {
            "nonfinite_steps": self.nonfinite.clone(),
            "measurement_faults": self.meas_faults.clone(),
            "reference_faults": self.ref_faults.clone(),
        }
        if self.observer is not None:
            out.update(self.observer.counters())
        return out

    _STATE: tuple[str, ...] = ("n", "u_prev", "nonfinite", "meas_faults", "ref_faults")
    """Attributes :meth:`state_dict` saves; a subclass extends the tuple with its own."""
    _FINITE: tuple[str, ...] = ("u_prev",)
    """Those of :attr:`_STATE` a step never lets become non-finite: a state with NaN there is refused."""

    def _state_defaults(self) -> dict[str, Callable[[], object]]:
        """Those of :attr:`_STATE` kept since an earlier version, with the value a state saved
        before gets (its factory); a subclass adds its own."""
        return {"ref_faults": lambda: torch.zeros_like(self.meas_faults)}  # counted since: 0

    def _state_templates(self) -> dict[str, torch.Tensor]:
        """The shape, dtype and device (as a tensor) of those of :attr:`_STATE` that may be
        ``None`` here, so that a loaded one is checked all the same; a subclass adds its own."""
        return {}

    def state_dict(self) -> dict:
        """Everything the next step depends on (tensors cloned)."""
        out = {a: _clone(getattr(self, a)) for a in self._STATE}
        if self.observer is not None:
            out["observer"] = self.observer.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; ``ValueError`` naming a missing part, a shape or dtype
        mismatch or a non-finite belief or weight, and then the controller is as it was (nothing
        half-loaded)."""
        backup = self.state_dict()
        try:
            self._load_state(state)
        except (ValueError, KeyError, TypeError):
            self._load_state(backup)
            raise

    def _load_state(self, state: dict) -> None:
        load_attrs(
            self,
            state,
            self._STATE,
            "controller",
            finite=self._FINITE,
            optional=self._state_defaults(),
            like=self._state_templates(),
        )
        if self.observer is not None:
            if "observer" not in state:
                raise ValueError("controller state: no 'observer' section")
            self.observer.load_state_dict(state["observer"])


def _clone(v):
    if isinstance(v, torch.Tensor):
        return v.clone()
    if isinstance(v, dict):
        return {k: _clone(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return type(v)(_clone(x) for x in v)
    return v
