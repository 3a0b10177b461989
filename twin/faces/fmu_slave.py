"""The FMI 2.0 co-simulation slave of the A-axis twin (pythonfmu): the source that
``a-axis fmu`` packages into the FMU, with the scenario it was built from.

Inputs ``tau_m`` (motor torque, Nm) and ``tau_cut`` (cutting torque on the gear, Nm), held over
each ``doStep``; with the embedded controller, ``x_d`` (rad) instead of ``tau_m``, which becomes
an output. Outputs ``theta``, ``theta_dot`` (true, rad and rad/s), ``theta_meas`` (the encoder,
rad) and ``mode`` (0 stuck, 1 fwd, 2 back). The scenario's ``[plant]`` and ``[sensors]`` values
are parameters, fixed after initialization. ``doStep`` takes any whole number of physics steps.

It runs on :class:`twin.core.twin.Twin` stepped one physics step at a time, so the twin's package
must be importable: the copy packaged beside this file is used unless the process has already
imported one.
"""

from __future__ import annotations

import json
import math
import sys
import tomllib
from pathlib import Path

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, String

CONFIG = "a_axis_fmu.json"        # written by twin/faces/fmu.py beside the scenario
SCENARIO = "a_axis_scenario.toml"
TIME_TOL = 1e-9                   # of a physics step: how far a step size may be off a multiple


class AAxis(Fmi2Slave):
    """The A-axis twin as a co-simulation unit."""

    author = "a-axis-twin"
    description = ("A-axis of a five-axis CNC milling head (motor, 2:1 belt, self-locking 90:1 "
                   "worm gear) on MuJoCo")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        res = Path(self.resources)
        self._config = cfg = json.loads((res / CONFIG).read_text(encoding="utf-8"))
        self._scenario = tomllib.loads((res / SCENARIO).read_text(encoding="utf-8"))
        self.description = cfg["description"]
        self.with_controller = bool(cfg["with_controller"])
        self.dt = float(cfg["dt_physics"])
        self.dt_control = float(cfg["dt_control"])
        self._values = dict(cfg["parameters"])     # "plant.mu" -> value, "sensors.velocity" ...
        self._span = None                         # s, setupExperiment's stop - start
        self._twin = None
        self._dirty = True
        x0 = self._scenario["sim"]["x0"]
        self.default_experiment = DefaultExperiment(
            start_time=0.0, stop_time=float(self._scenario["sim"]["duration"]),
            step_size=self.dt_control)
        self.tau_m = 0.0
        self.tau_cut = 0.0
        self.x_d = float(x0[0])
        self.theta, self.theta_dot = float(x0[0]), float(x0[1])
        self.theta_meas = float(x0[0])
        self.mode = 0
        self._failed = ""

        inp = dict(causality=Fmi2Causality.input, variability=Fmi2Variability.continuous)
        out = dict(causality=Fmi2Causality.output, variability=Fmi2Variability.continuous)
        if self.with_controller:
            self.register_variable(Real("x_d", start=self.x_d, description="reference angle "
                                        "(rad), tracked by the embedded controller", **inp))
        else:
            self.register_variable(Real("tau_m", start=0.0, description="motor torque (Nm), "
                                        "saturated by the torque limit", **inp))
        self.register_variable(Real("tau_cut", start=0.0, description="cutting torque on the "
                                    "gear (Nm)", **inp))
        for name, doc in (("theta", "A-axis angle (rad), true"),
                          ("theta_dot", "A-axis velocity (rad/s), true"),
                          ("theta_meas", "A-axis angle as the encoder shows it (rad)")):
            self.register_variable(Real(name, description=doc, getter=self._getter(name), **out),
                                   nested=False)
        self.register_variable(Integer("mode", description="power flow of the worm gear: 0 "
                                       "stuck, 1 fwd, 2 back", getter=self._getter("mode"),
                                       causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete), nested=False)
        if self.with_controller:
            self.register_variable(Real("tau_m", description="motor torque the controller "
                                        "commands (Nm, before saturation)",
                                        getter=self._getter("tau_m"), **out), nested=False)
        kinds = {float: Real, bool: Boolean, str: String}
        for name, value in self._values.items():
            cls = kinds[type(value)]
            self.register_variable(cls(name, start=value, causality=Fmi2Causality.parameter,
                                       variability=Fmi2Variability.fixed,
                                       description=cfg["docs"].get(name),
                                       getter=lambda n=name: self._values[n],
                                       setter=lambda v, n=name: self._set_parameter(n, v)),
                                   nested=False)

    # -- FMI -----------------------------------------------------------------------------------
    def _getter(self, name):
        def get():
            if self._dirty:            # initialization mode: outputs of the parameters as set
                self._build()
            return getattr(self, name)
        return get

    def _set_parameter(self, name, value):
        self._values[name] = type(self._values[name])(value)
        self._dirty = True

    def setup_experiment(self, start_time, stop_time, tolerance):
        if stop_time is not None and stop_time > start_time:
            self._span = float(stop_time) - float(start_time)
        self._dirty = True

    def exit_initialization_mode(self):
        if self._dirty:
            self._build()

    def do_step(self, current_time, step_size):
        if self._dirty:
            self._build()
        tw = self._twin
        n = round(step_size / self.dt)
        if n < 1 or abs(n * self.dt - step_size) > TIME_TOL * self.dt * max(n, 1):
            return self._fail(f"step size {step_size!r} s is not a whole number of physics "
                              f"steps of {self.dt!r} s")
        if tw.done or self._i + n > tw.n_steps:
            return self._fail(f"a step of {step_size!r} s from t = {tw.time:.6g} s goes past "
                              f"the end of the experiment ({tw.n_steps * self.dt:.6g} s)"
                              if tw.status == "ok" else f"the twin diverged: {tw.message}")
        loop = self._loop
        command = None if self.with_controller else float(self.tau_m)
        if self.with_controller:
            loop.setpoint = float(self.x_d)
        obs = loop.advance(n, command, float(self.tau_cut))
        self._i = tw.steps_done
        if self.with_controller:
            self.tau_m = loop.command
        self.theta, self.theta_dot = obs.theta, obs.theta_dot
        self.theta_meas = loop.measured_angle
        self.mode = int(obs.mode)
        if loop.status != "ok":
            return self._fail(f"the twin diverged: {tw.message}")
        return True

    def _fail(self, why: str) -> bool:
        """Refuse the step: pythonfmu returns fmi2Discard (the importer stops or retries)."""
        self._failed = why
        self.log(why, status=Fmi2Status.discard)
        return False

    # -- the twin ------------------------------------------------------------------------------
    def _build(self):
        """The twin of the parameters as set, at its initial state (and the controller)."""
        here = str(Path(__file__).resolve().parent)
        if "twin" not in sys.modules and here not in sys.path:
            sys.path.insert(0, here)
        from twin.core.loop import ClosedLoop
        from twin.core.runner import prepare
        from twin.core.scenario import as_scenario

        d = dict(self._scenario)
        plant = {k.split(".", 1)[1]: v for k, v in self._values.items() if k.startswith("plant.")}
        sensors = {k.split(".", 1)[1]: v for k, v in self._values.items()
                   if k.startswith("sensors.")}
        span = self._span if self._span is not None else float(d["sim"]["duration"])
        n = max(1, math.ceil(span / self.dt - TIME_TOL))
        d.update(plant=plant, sensors=sensors, disturbance={"kind": "none"})
        d.pop("expect", None)
        d["metrics"] = {**d.get("metrics", {}), "settle_time": 0.0}
        d["sim"] = {**d["sim"], "duration": n * self.dt}
        self._loop = loop = ClosedLoop.of(prepare(as_scenario(d)))
        self._twin = tw = loop.twin
        obs = loop.reset()
        if self.with_controller:
            loop.setpoint = float(self.x_d)
        self._i = 0
        self.theta, self.theta_dot = obs.theta, obs.theta_dot
        self.theta_meas = loop.measured_angle
        self.mode = int(obs.mode)
        self._dirty = False
