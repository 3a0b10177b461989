"""Digital twin of the A-axis of a five-axis CNC milling head.

The plant is the one of Zhao, Shi & Huang (2016), Control Engineering Practice 53, 1-13:
an AC servo motor, a 2:1 timing belt and a self-locking 90:1 worm gear turning the spindle
box. ``Twin`` is the steppable plant (reset, hold a torque, read the state); ``ClosedLoop``
is what a control period does on it (controller, encoder, saturation, hold, rows);
``simulate`` runs one scenario's closed loop and returns a :class:`Result`.
"""

from twin.errors import ModelError, ScenarioError, TwinError

__version__ = "0.1.0"

__all__ = ["simulate", "Twin", "ClosedLoop", "Observation", "PlantState", "Result",
           "load_scenario", "Scenario", "ScenarioError", "ModelError", "TwinError"]


def __getattr__(name):  # lazy: importing twin must not import mujoco
    if name == "simulate":
        from twin.core.runner import simulate
        return simulate
    if name in ("Twin", "PlantState"):
        from twin.core import twin as _twin
        return getattr(_twin, name)
    if name in ("ClosedLoop", "Observation"):
        from twin.core import loop
        return getattr(loop, name)
    if name == "Result":
        from twin.core.result import Result
        return Result
    if name in ("load_scenario", "Scenario"):
        from twin.core import scenario
        return getattr(scenario, name)
    raise AttributeError(name)
