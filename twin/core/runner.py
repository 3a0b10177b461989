"""Running a scenario: build its plant and controller (``prepare``), close the loop
(:class:`twin.core.loop.ClosedLoop`) and return the :class:`Result`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from twin.core.loop import ClosedLoop
from twin.errors import ScenarioError
from twin.core.plant import Plant
from twin.core.params import PlantParams
from twin.core.result import Result
from twin.core.scenario import Scenario, as_scenario
from twin.core.twin import build_plant


def nominal_plant(plant: Plant):
    """The controllers' view of a plant (controllers.NominalPlant)."""
    from controllers import NominalPlant
    d = plant.derived
    return NominalPlant(A=d.A, J_g=d.J_g, C1=d.C1, C2=d.C2, g1=d.g1, g2=d.g2, i_b=d.i_b,
                        load_mass=d.load_mass, load_arm=d.load_arm, gravity=d.gravity,
                        torque_limit=d.torque_limit, i_wg=d.i_wg)


@functools.lru_cache(maxsize=4)
def default_plant(path: str) -> Plant:
    return Plant(PlantParams(), path)


@dataclass
class Prepared:
    """A validated scenario with its plant and controller, ready to run."""
    scenario: Scenario
    plant: Plant
    controller: object
    controller_params: dict


def prepare(scenario, controller=None, reuse: Plant | None = None) -> Prepared:
    """Build the plant and controller and check what needs them; ScenarioError on bad input.
    ``reuse``: a finished run's plant that nobody uses any more, whose compiled model and
    data the new plant takes over when it can (see Plant)."""
    sc = as_scenario(scenario)
    src = sc.source
    plant = build_plant(sc, reuse)
    params = {}
    if controller is None:
        import controllers
        nominal = nominal_plant(plant if sc.controller.nominal == "plant"
                                else default_plant(plant.path))
        try:
            controller = controllers.make(sc.controller.kind, dict(sc.controller.params),
                                          nominal=nominal, dt=sc.sim.dt_control)
        except controllers.ControllerConfigError as e:
            key = getattr(e, "key", None)
            where = "controller" + (f".{key}" if key else "")
            raise ScenarioError(where, getattr(e, "why", None) or str(e), src) from None
        params = dict(getattr(controller, "params", {}) or {})
    for name in ("reset", "__call__"):
        if not callable(getattr(controller, name, None)):
            raise ScenarioError("controller", f"{type(controller).__name__} has no {name}()", src)
    if getattr(controller, "signals", ()) and not callable(getattr(controller, "internals", None)):
        raise ScenarioError("controller", f"{type(controller).__name__} declares signals "
                            "but has no internals() to give their values", src)
    return Prepared(sc, plant, controller, params or dict(sc.controller.params))


def simulate(scenario, controller=None, progress=None) -> Result:
    """Run one scenario (a Scenario, a parsed dict, or a path) and return its Result.

    ``controller``: an object following the controller protocol (controllers.Controller) to
    use instead of the scenario's ``[controller]``. ``progress(fraction)`` is called now and
    then with the simulated fraction done.
    """
    prep = scenario if isinstance(scenario, Prepared) else prepare(scenario, controller)
    return run(prep, progress)


def run(prep: Prepared, progress=None, observer=None, sink=None) -> Result:
    """The closed loop of a prepared scenario, run whole (:meth:`ClosedLoop.run`)."""
    return ClosedLoop.of(prep).run(progress, observer, sink)
