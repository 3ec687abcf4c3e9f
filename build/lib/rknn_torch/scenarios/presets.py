"""The paper's scenarios as plain objects: ``paper("tts_noise_staircase")`` → a :class:`Scenario`.

The paper (section 5) runs each plant in three cases — nominal, measurement noise, a time-varying
uncertain parameter — with a staircase and a sinusoidal reference in the nominal case. Its data:

- three tanks (5.1): noise σ = 0.05 m on y1, y2; az13(t) = 0.52 + 0.28 sin(2πt/150), t in s,
  estimated, with r = (0.25, 0.2) m.
- Van de Vusse (5.2): noise σ = 0.01 mol/l on C_B and 0.001 K on T; C_A0(t) = 5 + 0.5 sin(2πt/10),
  t in h, estimated, with r = (0.95, 407.25).

The references' exact shapes are not given; ours resemble Figs. 8, 11, 17 and 19 (a staircase on
the first output, the second held; sinusoids). This module is the one source of that data: the
plant files ``conf/plant/<plant>.yaml`` mirror it for the Hydra layer, and a test fails if the two
differ (``tests/test_presets.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .cases import Case, ParameterLaw
from .references import Constant, Sinusoid, Staircase


@dataclass(frozen=True)
class PlantScenarios:
    """One plant's scenario data (what ``conf/plant/<name>.yaml`` holds besides the name)."""

    noise_std: tuple[float, ...]
    uncertain: dict[str, ParameterLaw]
    uncertain_estimate: tuple[str, ...]
    uncertain_reference: tuple[float, ...]
    uncertain_steps: int
    staircase: Staircase
    staircase_steps: int
    sinusoid: Sinusoid
    sinusoid_steps: int
    constant: Constant
    constant_steps: int


PLANT_SCENARIOS: dict[str, PlantScenarios] = {
    "three_tank": PlantScenarios(
        noise_std=(0.05, 0.05),  # m
        uncertain={"az13": ParameterLaw(0.52, 0.28, 150.0)},  # t in s
        uncertain_estimate=("az13",),
        uncertain_reference=(0.25, 0.2),  # m
        uncertain_steps=600,  # s: four periods of az13
        staircase=Staircase(times=(0, 160, 320, 480, 640), levels=((0.15, 0.2, 0.25, 0.3, 0.2), (0.15,))),
        staircase_steps=800,
        sinusoid=Sinusoid(offset=(0.2, 0.15), amplitude=(0.05, 0.03), period=(200.0, 300.0)),
        sinusoid_steps=800,
        constant=Constant(value=(0.25, 0.2)),
        constant_steps=400,
    ),
    "van_de_vusse": PlantScenarios(
        noise_std=(0.01, 0.001),  # mol/l, K
        uncertain={"C_A0": ParameterLaw(5.0, 0.5, 10.0)},  # t in h
        uncertain_estimate=("C_A0",),
        uncertain_reference=(0.95, 407.25),
        uncertain_steps=4000,  # 40 h: four periods of C_A0
        staircase=Staircase(times=(0, 10, 20, 30, 40), levels=((0.95, 1.0, 0.95, 0.9, 0.95), (407.25,))),
        staircase_steps=5000,  # 50 h
        sinusoid=Sinusoid(offset=(0.95, 407.25), amplitude=(0.05, 0.0), period=(10.0, 10.0)),
        sinusoid_steps=5000,
        constant=Constant(value=(1.0, 407.25)),
        constant_steps=1000,
    ),
}


def plant_scenarios(plant: str) -> PlantScenarios:
    """The paper's scenario data of a built-in plant."""
    try:
        return PLANT_SCENARIOS[plant]
    except KeyError:
        raise ValueError(
            f"no paper scenarios for plant {plant!r}; known: {sorted(PLANT_SCENARIOS)}"
        ) from None


@dataclass(frozen=True)
class Scenario:
    """A plant, a case, a reference and a length: everything a run needs besides the controller.

    ``controller(**kw)`` builds the RK-NN controller the scenario's case implies (its expected
    noise, its estimated parameters); ``simulate(controller)`` the harness around any controller;
    ``metrics(traj)`` the run's metrics (:func:`rknn_torch.sim.compute_metrics`).
    """

    name: str
    plant: str
    case: Case
    reference: Constant | Staircase | Sinusoid
    steps: int
    param_amplitude: dict[str, float] = field(default_factory=dict)

    def controller(self, config=None, **kwargs):
        """An :class:`~rknn_torch.control.RKNNController` for this scenario (``kwargs``: its keywords)."""
        from ..control import RKNNController

        kwargs.setdefault("noise_std", tuple(self.case.noise_std))
        kwargs.setdefault("estimate", tuple(self.case.estimate))
        return RKNNController(self.plant, config, **kwargs)

    def simulate(self, controller, **kwargs):
        """A :class:`~rknn_torch.sim.Simulation` of ``controller`` in this scenario."""
        from ..sim import Simulation

        return Simulation(controller, self.case, self.reference, **kwargs)

    def metrics(self, traj, plant=None, lead: int = 5) -> dict:
        """The metrics of a run of this scenario (steady-state errors over the reference's stretches,
        each window ending ``lead`` steps — the default horizon K — before a switch)."""
        from ..plants import make_plant
        from ..sim import compute_metrics

        pl = plant if plant is not None else make_plant(self.plant)
        return compute_metrics(traj, pl, self.reference.stretches(traj.t), self.param_amplitude, lead=lead)


PAPER: dict[str, tuple[str, str, str]] = {
    "tts_nominal_staircase": ("three_tank", "nominal", "staircase"),  # Fig. 8–10
    "tts_nominal_sinusoid": ("three_tank", "nominal", "sinusoid"),  # Fig. 11–12
    "tts_noise_staircase": ("three_tank", "noise", "staircase"),  # Fig. 13–14
    "tts_uncertain": ("three_tank", "uncertain", "uncertain"),  # Fig. 15–16
    "vdv_nominal_staircase": ("van_de_vusse", "nominal", "staircase"),  # Fig. 17–18
    "vdv_nominal_sinusoid": ("van_de_vusse", "nominal", "sinusoid"),  # Fig. 19–20
    "vdv_noise_staircase": ("van_de_vusse", "noise", "staircase"),  # Fig. 21–22
    "vdv_uncertain": ("van_de_vusse", "uncertain", "uncertain"),  # Fig. 23–24
}
"""The paper's eight experiments: name → (plant, case, reference)."""


def make_case(plant: str, case: str) -> Case:
    """The paper's ``nominal``, ``noise`` or ``uncertain`` case of a built-in plant."""
    d = plant_scenarios(plant)
    if case == "nominal":
        return Case(name="nominal")
    if case == "noise":
        return Case(name="noise", noise_std=d.noise_std)
    if case == "uncertain":
        return Case(name="uncertain", param_laws=dict(d.uncertain), estimate=d.uncertain_estimate)
    raise ValueError(f"unknown case {case!r}; known: nominal, noise, uncertain")


def paper(name: str) -> Scenario:
    """One of the paper's eight experiments (:data:`PAPER`), e.g. ``paper("vdv_uncertain")``."""
    if name not in PAPER:
        raise ValueError(f"unknown paper scenario {name!r}; known: {sorted(PAPER)}")
    plant, case, ref = PAPER[name]
    d = plant_scenarios(plant)
    if ref == "uncertain":
        reference, steps = Constant(value=d.uncertain_reference), d.uncertain_steps
    else:
        reference, steps = getattr(d, ref), getattr(d, f"{ref}_steps")
    c = make_case(plant, case)
    amps = {n: law.amplitude for n, law in c.param_laws.items()}
    return Scenario(name=name, plant=plant, case=c, reference=reference, steps=steps, param_amplitude=amps)
