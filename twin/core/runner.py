"""Running a scenario: build its plant and controller, close the loop over the steppable
twin (:class:`twin.core.twin.Twin`) and return the :class:`Result`.
"""

from __future__ import annotations

import functools
import numbers
import time
from dataclasses import dataclass

import numpy as np

from twin.errors import ScenarioError
from twin.core.plant import Plant
from twin.core.params import PlantParams
from twin.core.result import Result
from twin.core.scenario import Scenario, as_scenario
from twin.core.twin import Twin, build_plant


def nominal_plant(plant: Plant):
    """The controllers' view of a plant (controllers.NominalPlant)."""
    from controllers import NominalPlant
    d = plant.derived
    return NominalPlant(A=d.A, J_g=d.J_g, C1=d.C1, C2=d.C2, g1=d.g1, g2=d.g2, i_b=d.i_b,
                        load_mass=d.load_mass, load_arm=d.load_arm, gravity=d.gravity,
                        torque_limit=d.torque_limit)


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


def prepare(scenario, controller=None) -> Prepared:
    """Build the plant and controller and check what needs them; ScenarioError on bad input."""
    sc = as_scenario(scenario)
    src = sc.source
    plant = build_plant(sc)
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


CONTROLLER_FAILED = "controller_failed"   # Result.status when the controller broke


class ControllerFailed(Exception):
    """The controller raised, or returned something that is not a torque (at time ``t``)."""

    def __init__(self, controller, t: float, why: str):
        self.t = t
        super().__init__(f"controller {type(controller).__name__} failed at t = {t:.4f} s: "
                         f"{why}")


def _why(e: BaseException) -> str:
    return " ".join(f"{type(e).__name__}: {e}".split())


def as_torque(u) -> float:
    """A controller's output as a torque (Nm): a real number, nothing else."""
    if isinstance(u, bool) or not isinstance(u, numbers.Real):
        text = repr(u)
        raise TypeError(f"returned {type(u).__name__} {text[:40]}"
                        f"{'...' if len(text) > 40 else ''}, not a torque (a real number, Nm)")
    return float(u)


def run(prep: Prepared, progress=None, observer=None, sink=None) -> Result:
    """The closed loop: the controller on the twin, one control period at a time.

    A controller that raises (even SystemExit) or returns something that is not a number
    ends the run with status ``controller_failed``; the Result holds every control period
    finished before it.

    ``observer(twin, obs, tau, signals)``, if given, is called after every control period
    (``obs`` what the controller saw, ``tau`` its output, ``signals`` its internal signals or
    None); a true return ends the run there, with status "interrupted" (twin.faces.live uses it to
    stream, pace and stop a run; without it the loop does nothing more).

    An unbounded scenario (``sim.duration = inf``) runs until the observer stops it (or it
    diverges); every full window of rows (``Twin.window_periods``) is handed to
    ``sink(partial Result)`` and dropped, so memory stays bounded; the Result returned holds
    the last window.
    """
    twin = Twin(prep.scenario, prep.plant)
    if twin.unbounded and observer is None:
        raise ScenarioError("sim.duration", "inf runs until stopped: only a live run can "
                            "(a-axis run --realtime, or an observer that stops it)",
                            prep.scenario.source)
    ctrl = prep.controller
    sig_names = tuple(getattr(ctrl, "signals", ()) or ())
    internals = getattr(ctrl, "internals", None) if sig_names else None
    nsig = len(sig_names)
    SIGK = []
    K = twin.n_control
    if K is None:                   # unbounded: no fraction to report
        progress = None
    every = max((K or 1) // 20, 1)
    window = twin.window_periods if twin.unbounded else 0
    step = twin.step
    failed = None
    t_wall = time.perf_counter()
    obs = twin.reset()
    try:
        ctrl.reset()
    except (Exception, SystemExit) as e:
        failed = ControllerFailed(ctrl, 0.0, "reset(): " + _why(e))
    k = 0
    stopped = False
    while failed is None and not twin.done:
        try:   # zero-cost unless it raises (CPython 3.11)
            u = ctrl(obs.t, obs.measurement)
            tau = u if type(u) is float else as_torque(u)
            if internals is not None:
                row = internals()
                if len(row) != nsig:
                    raise ValueError(f"internals() returned {len(row)} values for the "
                                     f"{nsig} signals {', '.join(sig_names)}")
                SIGK.append(row)
        except (Exception, SystemExit) as e:
            failed = ControllerFailed(ctrl, obs.t, _why(e))
            break
        seen, obs = obs, step(tau)
        k += 1
        if progress is not None and (k - 1) % every == 0:
            progress((k - 1) / K)
        if observer is not None and observer(twin, seen, tau,
                                             SIGK[-1] if internals is not None else None):
            stopped = True
            break
        if window and k % window == 0 and not twin.done:   # a full window of a live twin
            if sink is not None:
                sink(result_of(twin, prep, SIGK, sig_names, time.perf_counter() - t_wall))
            twin.flush()
            SIGK.clear()
    wall = time.perf_counter() - t_wall
    result = result_of(twin, prep, SIGK, sig_names, wall, progress, failed)
    if stopped and result.status == "ok":
        result.status = "interrupted"
        result.message = f"stopped at t = {result.duration:.4f} s"
    return result


def result_of(twin: Twin, prep: Prepared, sig_rows: list, sig_names: tuple, wall: float,
              progress=None, failed: ControllerFailed | None = None) -> Result:
    """The Result of a finished (or stopped) twin run with the controller's logged signals."""
    status, message = twin.status, twin.message
    h = twin.history()
    try:
        SIG = np.asarray(sig_rows, dtype=float).reshape(len(sig_rows), len(sig_names))
    except (TypeError, ValueError) as e:   # a signal that is not a number: keep what is
        j = _first_bad_row(sig_rows)
        failed = failed or ControllerFailed(prep.controller, float(twin.t_control[j]),
                                            f"internals() returned a non-number: {_why(e)}")
        sig_rows = sig_rows[:j]
        SIG = np.asarray(sig_rows, dtype=float).reshape(len(sig_rows), len(sig_names))
    if failed is not None:
        status, message = CONTROLLER_FAILED, str(failed)
    sig_units = tuple(getattr(prep.controller, "units", ()) or ())
    signals = {name: SIG[:, j] for j, name in enumerate(sig_names)}
    k_done = len(twin._TAU)
    if progress is not None:
        progress(1.0)
    return Result(
        scenario=twin.scenario, t=h["t"], theta=h["theta"], theta_dot=h["theta_dot"],
        theta_ref=h["theta_ref"], theta_ref_dot=h["theta_ref_dot"], theta_meas=h["theta_meas"],
        tau_m=h["tau_m"], mode=h["mode"], tau_load=h["tau_load"], p_loss=h["p_loss"],
        t_control=twin.t_control[:len(sig_rows) if sig_names else k_done], signals=signals,
        signal_units=dict(zip(sig_names, sig_units)), tau_cmd=h["tau_cmd"], status=status,
        message=message, wall_time_s=wall, derived=twin.plant.derived.as_dict(),
        plant=twin.plant, controller_params=prep.controller_params)


def _first_bad_row(rows: list) -> int:
    for j, row in enumerate(rows):
        try:
            [float(x) for x in row]
        except (TypeError, ValueError):
            return j
    return len(rows)
