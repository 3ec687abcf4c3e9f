"""Offline pretraining of the RK-NN weights Θ on the nominal RK model (a warm start for runs).

``pretrain(cfg, out_dir) -> Path`` (what ``scripts/pretrain.py`` wraps) trains Θ **without the
true plant**: the closed loop's "true plant" is the RK model itself with the nominal parameters,
and every step of the design below uses only the model, the controller and the objective the
runs use. The result is a checkpoint (:mod:`rknn_torch.checkpoint`) that any run or sweep loads
with ``controller.init=<path>``.

Design (three phases; each logged to TensorBoard and shown on the progress bar):

1. **Collect.** The same closed loop as a run (:class:`~rknn_torch.sim.Simulation` of the RK-NN controller: EKF, u⁻,
   K-step prediction, δu, one trust-region LM step per sampling step, u* applied) over
   ``pretrain.batch`` environments for ``pretrain.steps`` steps, with

   - the truth replaced by ``PlantSimulator(model plant, nominal θ, substeps = model.substeps,
     tableau = model.tableau)``: one sampling period of the simulator is then exactly
     :meth:`RKModel.step <rknn_torch.model.RKModel.step>` with the nominal parameters (the
     three-tank smoothed flows ``flow_eps = 1e-4`` included), plus the simulator's physical clamp
     (levels ≥ 0) that never acts inside the operating range. ``sim.*`` of a run plays no part.
   - randomised references: per environment a staircase whose levels are drawn uniformly in the
     plant's operating range — the hull of every reference in ``conf/plant/<plant>.yaml``
     (staircase, sinusoid, constant, uncertain case), widened by ``range_margin``·y_scale — each
     new level within ``max_jump``·y_scale of the previous one (the scenarios' steps are
     0.5–1 y_scale), and kept only where a steady state with inputs inside their bounds exists
     (damped Newton on f(x, u) = 0, g(x) = r, nominal θ). Hold times are uniform in
     [hold_min, hold_max] steps; at a switch only one output changes with probability
     ``single_change``. The run lengths (``steps``, ``validate_steps``, ``hold_min``,
     ``hold_max``) are the plant's where the section leaves them null (:func:`resolve_run_lengths`):
     a fit that never sees a settled level (holds shorter than the plant's slowest open-loop time
     constant, which the summary then notes) has learned transients only — on the three tanks it
     holds y2 worse while y1 steps than a fit of 40–800-step holds in runs of 900, which their
     plant file sets (ISE 2.57× against 1.61× the cold start's).
   - randomised initial states: the steady state of another feasible random level (so an
     environment starts with a set-point step, like the three-tank staircase), the plant's
     documented steady state for a fraction ``nominal_start`` of the environments (where the
     scenarios start) and a reference starting at rest for a fraction ``start_at_rest``.
   - the case's measurement noise if ``case=noise`` (counter-based, per environment, seed 1 by
     default so that pretraining never sees a run's own noise stream).
   - with ``collect_param_shift`` = s > 0 (null: the plant's ``pretrain_param_shift``), the
     uncertain parameters of the plant's ``uncertain:`` section held per environment at a uniform
     draw in centre ± s·half-width of their range (:func:`collected_params`), in the truth and in
     the model alike (the observer's θ̂[0], no estimator), and with the PI start the network's
     ``th_<name>`` features, which read θ̂: a fit of the nominal model alone learns where the
     nominal model's inputs rest, which a drifting plant's do not (measured on the CSTR's
     uncertain case, docs/pretraining.md). The validation stays on the nominal model, and the
     references and initial states are still drawn for it (feasibility and steady states with
     the nominal θ): an environment starts near, not at, its drawn plant's rest.

   Every step records the features C[n] (through a recording wrapper around the loop's
   feature builder — one call per step, checked), x̃[n] and r: one sample of the K-step
   objective per environment and step, exactly the loop's (tests reproduce u⁺ and F from them).

2. **Fit.** One Θ for all samples (a random subsample of ``fit_samples``): Levenberg–Marquardt on
   the pooled K-step loss

       L(Θ) = mean_samples ‖ê_s(f_NN(Θ, C_s))‖²,  ê_s the run's residual (eqs. 5, 71: errors over
                                                  the horizon, √λ Δu and input-bound rows)

   with the structured Jacobian of the runs (J_s = J_m,s G_s, eq. 6), the normal equations
   summed over samples (Z × Z), the relative damping μ·(trace/Z + floor) and Nielsen's
   gain-ratio rule of :mod:`rknn_torch.control.lm`. ``fit_imitation`` = β > 0 adds
   β·mean_s ‖f_NN(Θ, C_s) − u_box,s‖² (:class:`Imitation`: u_box each sample's optimum over the
   input box; measured, no built-in plant is better for it on every aim, docs/pretraining.md), and
   ``fit_rest_hold`` = γ > 0 γ·mean_s ‖f_NN(Θ, C°_s) − u_s[n−1]‖² (:class:`RestHold`: C°_s the
   sample's features at rest at its reference; it weakens the network's pull toward the nominal
   u_ss, which is the nominal K-step optimum's own — measured on the CSTR, it trades the held-out
   staircase for the uncertain case, docs/pretraining.md).
   With ``fit_start=pi`` (the default) the collecting loop starts from the generic PI law
   written into the network
   (:func:`rknn_torch.control.pid_embedding.embed_pi`; the network grows to
   max(S, 2 n_y, ``plant.pretrain_neurons``) neurons and gets the e, Δe features the law needs,
   and with ``preview_features`` — null: the plant's ``pretrain_preview`` — the preview errors
   pe<q>_<k>, k = 1..K, that let it see a set-point change the K-step objective already scores)
   and the fit runs twice, from the enlarged network's cold start and from the PI law; the one
   with the lower loss is the round's result and both are selection candidates. Otherwise it
   starts from the cold start of a default run (``fit_start=cold``) or the best of that and every
   environment's final Θ on the same samples (``fit_start=best``; measured: the final Θs' centres
   drift far out — up to 4.6 scaled units on Van de Vusse — and a warm start from them degraded a
   5000-step noise run).

   Why pool instead of keeping one environment's Θ: the online LM fits Θ to the last few
   samples of its environment, so a final Θ knows its own last set-points (measured: in closed
   loop the final Θs behave like the cold start); and Θ holds RBF centres, so an element-wise
   mean or median across environments mixes unrelated neurons. The pooled fit is one coherent Θ
   that minimises the objective the online LM and δu then work on, so u⁻ = f_NN(Θ, C) starts
   nearer the K-step optimum.

3. **Select** (``validate_batch`` > 0): a closed loop on fresh random staircases (other
   environment ids, the same nominal-model truth) runs the cold start, the unfitted PI start
   (``fit_start=pi``) and each fit with its output weights scaled, W·α for α in
   ``select_scales``, side by side on the same references. A candidate is eligible when its
   early ISE summed over the environments is nowhere above the cold start's (``select_ise_tol``)
   *and* no environment's ISE over the whole validation run, of any output, is above the cold
   start's in that environment by more than ``select_worst_tol`` = 5 % — the issue a user cares
   about is the worst case, and a warm start that helps on average but ruins one staircase is
   not worth loading — and when its early δu share is at least ``select_min_gain`` = 5 % below
   the cold start's. Among the eligible ones the lowest early δu share
   (:func:`validation_fitness`) is saved. The reference row is the cold start of the *configured*
   network, in a loop of its own when the PI start enlarged the network (the enlarged network's
   cold start is then one more candidate). The cold start's own weights and network — those of a
   default run (seed 0, environment 0, :func:`run_cold_start`) — are kept when no candidate beats
   them, so a default run warm-started from such a checkpoint is its cold start, bit for bit,
   rather than something worse, and the summary says so in one line ("warm start = cold start").

   With ``validate_held`` = m > 0 (8 by default) the candidates run once more, on m other random
   staircases that each hold one output (staircase j: output j mod n_y) at its initial level for
   the whole run while the others step, and none may hold that output worse than the cold start
   by more than ``select_worst_tol`` (:func:`held_excess`). The paper's three-tank staircases hold
   y2 while y1 steps; on the selection's other staircases every output moves, so a held output's
   coupling error — tiny beside a stepping output's ISE — is invisible there (measured: the
   three-tank fit the selection keeps without it makes y2's ISE on the paper's staircase 1.6×
   the cold start's, and the fits raise a held output's error here to 3–75 times the cold
   start's; the CSTR's pass, docs/pretraining.md).

   With ``validate_param_shift`` = s > 0 the same candidates run once more on the same staircases
   with the truth's uncertain parameters at centre ± s·half-width of their range in the plant's
   ``uncertain:`` section (for a sinusoid law offset ± s·amplitude; the two ends in alternate
   environments, constant; the plant's estimator on), and must pass the early-ISE and
   worst-environment tests there as well. A fitted network learns where the
   nominal model's inputs rest (its rest gain, :func:`rknn_torch.control.diagnostics.rest_gain`);
   on a plant whose parameters are not the model's, δu then pushes against it on every step. The
   documented range is design knowledge (a robust design would use it too); the law's time course
   is the true plant's and is not used.

``pretrain.rounds`` > 1 repeats 1–2 with the fitted Θ as every environment's start (data from
the warm-started loop, DAgger-style).

Output directory: ``controller.pt`` (Θ as ``(1, Z)``, broadcast by ``load_controller`` to any
batch; plant, feature names, n_u, neurons, T_c, format version and the config with a
``pretrain_summary``), ``summary.json``, TensorBoard event files under ``tb/`` (``collect/*``
per step: mean objective F, RMS error, δu share, median μ; ``fit/*`` per LM iteration: loss, μ,
accepted; ``validate/fitness`` per candidate; the summary as text). ``threads: 1`` by default:
one intra-op thread is faster at these tensor sizes, and far faster on a shared machine
(measured: a 3200-sample rollout 10 ms with one thread, 240 ms with two on a busy 2-core box).

Layout, split by phase: :mod:`.settings` (the ``pretrain:`` section, its run lengths, the
Hydra schema), :mod:`.references` (operating range, steady states, random staircases),
:mod:`.params` (the uncertain parameters' range: shifted and drawn parameters), :mod:`.collecting`
(the collecting loop, its samples, the early metrics), :mod:`.fit` (the pooled LM and its terms),
:mod:`.select` (the closed-loop selection and its vetoes), :mod:`.checks` (the configuration's
checks), :mod:`.summary` (the printed summary) and :mod:`.run` (:func:`pretrain`, the phases in
order). This package exports what users and scripts call.
"""

from .checks import validate_pretrain
from .collecting import Samples, collect, early_metrics, make_loop, nominal_model_truth, run_cold_start
from .fit import (
    FitResult,
    Imitation,
    RestHold,
    imitation_beta,
    imitation_targets,
    pooled_lm,
    pooled_loss,
    pooled_normal_equations,
    rest_features,
)
from .params import collect_shift, collected_params, law_range, param_features, shifted_params
from .references import Scenario, operating_range, random_scenario, steady_states
from .run import check_own_source, pretrain
from .select import held_excess, scale_output_weights, validation_fitness
from .settings import (
    RUN_LENGTHS,
    PretrainConfig,
    PretrainSettings,
    length_source,
    register_configs,
    resolve_run_lengths,
    settings_of,
)
from .summary import format_summary

__all__ = [
    "RUN_LENGTHS",
    "FitResult",
    "Imitation",
    "PretrainConfig",
    "PretrainSettings",
    "RestHold",
    "Samples",
    "Scenario",
    "check_own_source",
    "collect",
    "collect_shift",
    "collected_params",
    "early_metrics",
    "format_summary",
    "held_excess",
    "imitation_beta",
    "imitation_targets",
    "law_range",
    "length_source",
    "make_loop",
    "nominal_model_truth",
    "operating_range",
    "param_features",
    "pooled_lm",
    "pooled_loss",
    "pooled_normal_equations",
    "pretrain",
    "random_scenario",
    "register_configs",
    "resolve_run_lengths",
    "rest_features",
    "run_cold_start",
    "scale_output_weights",
    "settings_of",
    "shifted_params",
    "steady_states",
    "validate_pretrain",
    "validation_fitness",
]
