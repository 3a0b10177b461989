"""The FMI 2.0 co-simulation slave of the A-axis twin (pythonfmu): the source that
``a-axis fmu`` packages into the FMU, with the scenario it was built from.

Inputs ``tau_m`` (motor torque, Nm) and ``tau_cut`` (cutting torque on the gear, Nm), held over
each ``doStep``; with the embedded controller, ``x_d`` (rad) instead of ``tau_m``, which becomes
an output. Outputs ``theta``, ``theta_dot`` (true, rad and rad/s), ``theta_meas`` (the encoder,
rad) and ``mode`` (0 stuck, 1 fwd, 2 back). The scenario's ``[plant]`` and ``[sensors]`` values
are parameters, fixed after initialization. ``doStep`` takes any whole number of physics steps.

It drives :class:`twin.core.loop.ClosedLoop` (``advance``: any whole number of physics steps,
the embedded controller at its control instants), so the twin's package must be importable: the copy packaged beside this file is used unless the process has already
imported one. At import it needs only the standard library and pythonfmu (packaged too); the
twin (numpy, mujoco) is imported when the experiment is set up.

The FMI 2.0 state machine (docs/fmu.md): pythonfmu 0.7 reports every Python exception as
fmi2Fatal and then frees the slave (a following call crashes the host), and returns fmi2OK
from every call but doStep otherwise. So nothing here raises: a call the standard forbids is
logged with status fmi2Error and has no effect; a bad experiment (its setup, a parameter the
twin cannot be built from) puts the instance in an error state; doStep refuses (fmi2Discard,
with the reason logged) in any state but stepping, in the error state, and any step it cannot
take.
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
HOST_NEEDS = "numpy and mujoco 4.x"
# states of the FMI 2.0 co-simulation state machine (as far as the slave tells them apart)
INSTANTIATED, INITIALIZATION, STEPPING, TERMINATED, ERROR = (
    "instantiated", "initialization mode", "stepping", "terminated", "error")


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
        self._state, self._failed = INSTANTIATED, ""
        self._start, self._span = 0.0, None       # s: setupExperiment's start, stop - start
        self._setup = False                       # setupExperiment was called (and held)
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
        self._register(cfg)

    def _register(self, cfg):
        inp = dict(causality=Fmi2Causality.input, variability=Fmi2Variability.continuous)
        out = dict(causality=Fmi2Causality.output, variability=Fmi2Variability.continuous)
        if self.with_controller:
            self._input("x_d", "reference angle (rad), tracked by the embedded controller", inp)
        else:
            self._input("tau_m", "motor torque (Nm), saturated by the torque limit", inp)
        self._input("tau_cut", "cutting torque on the gear (Nm)", inp)
        outputs = [("theta", "A-axis angle (rad), true"),
                   ("theta_dot", "A-axis velocity (rad/s), true"),
                   ("theta_meas", "A-axis angle as the encoder shows it (rad)")]
        if self.with_controller:
            outputs.append(("tau_m", "motor torque the controller commands (Nm, before "
                            "saturation)"))
        for name, doc in outputs[:3]:
            self.register_variable(Real(name, description=doc, getter=self._getter(name),
                                        setter=self._refuse_output(name), **out), nested=False)
        self.register_variable(Integer("mode", description="power flow of the worm gear: 0 "
                                       "stuck, 1 fwd, 2 back", getter=self._getter("mode"),
                                       setter=self._refuse_output("mode"),
                                       causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete), nested=False)
        for name, doc in outputs[3:]:
            self.register_variable(Real(name, description=doc, getter=self._getter(name),
                                        setter=self._refuse_output(name), **out), nested=False)
        kinds = {float: Real, bool: Boolean, str: String}
        for name, value in self._values.items():
            cls = kinds[type(value)]
            self.register_variable(cls(name, start=value, causality=Fmi2Causality.parameter,
                                       variability=Fmi2Variability.fixed,
                                       description=cfg["docs"].get(name),
                                       getter=lambda n=name: self._values[n],
                                       setter=lambda v, n=name: self._set_parameter(n, v)),
                                   nested=False)

    def _input(self, name, doc, kw):
        def setter(v):
            if self._state == TERMINATED:
                return self._error(f"setReal({name}) after fmi2Terminate: ignored")
            setattr(self, name, float(v))
        self.register_variable(Real(name, start=getattr(self, name), description=doc,
                                    setter=setter, **kw), nested=False)

    def _refuse_output(self, name):
        def setter(v):
            self._error(f"{name} is an output: it cannot be set (set {v!r} ignored)")
        return setter

    # -- refusing without raising ----------------------------------------------------------------
    def _error(self, why: str, latch: bool = False) -> None:
        """Log ``why`` with status fmi2Error; ``latch``: the instance is in the error state
        (every doStep refused) until fmi2Reset."""
        self.log(why, status=Fmi2Status.error)
        if latch and self._state != ERROR:       # the first error is the one to tell
            self._state, self._failed = ERROR, why

    def _discard(self, why: str) -> bool:
        """Refuse the step: pythonfmu returns fmi2Discard (the importer stops or retries)."""
        self.log(why, status=Fmi2Status.discard)
        return False

    def _guarded(self, what, fn, *args, default=None):
        try:
            return fn(*args)
        except Exception as e:       # noqa: BLE001 - pythonfmu would make it fmi2Fatal
            self._error(f"{what}: {type(e).__name__}: {e}", latch=True)
            return default

    def _access(self, what, access, vrs, values=None):
        """A get or set of value references, each checked: an unknown one or one of another
        type is logged (fmi2Error) instead of raised."""
        out = []
        for j, vr in enumerate(vrs):
            var = self.vars.get(vr)
            if var is None or not isinstance(var, access):
                self._error(f"{what}: no {access.__name__} variable with value reference {vr}")
                out.append(None)
                continue
            if values is None:
                out.append(self._guarded(f"{what}({var.name})", var.getter))
            else:
                self._guarded(f"{what}({var.name})", var.setter, values[j])
        return out

    def _got(self, values, cast, zero):
        return [zero if v is None else cast(v) for v in values]

    def get_real(self, vrs):
        return self._got(self._access("getReal", Real, vrs), float, 0.0)

    def get_integer(self, vrs):
        return self._got(self._access("getInteger", Integer, vrs), int, 0)

    def get_boolean(self, vrs):
        return self._got(self._access("getBoolean", Boolean, vrs), bool, False)

    def get_string(self, vrs):
        return self._got(self._access("getString", String, vrs), str, "")

    def set_real(self, vrs, values):
        self._access("setReal", Real, vrs, values)

    def set_integer(self, vrs, values):
        self._access("setInteger", Integer, vrs, values)

    def set_boolean(self, vrs, values):
        self._access("setBoolean", Boolean, vrs, values)

    def set_string(self, vrs, values):
        self._access("setString", String, vrs, values)

    # -- FMI -----------------------------------------------------------------------------------
    def _getter(self, name):
        def get():
            if self._dirty and self._state in (INITIALIZATION, STEPPING):
                self._build()        # initialization mode: outputs of the parameters as set
            return getattr(self, name)
        return get

    def _set_parameter(self, name, value):
        if self._state not in (INSTANTIATED, INITIALIZATION):
            return self._error(f"{name} is a fixed parameter: it can be set only before "
                               f"fmi2ExitInitializationMode (set {value!r} ignored; the run "
                               f"goes on with {self._values[name]!r})")
        self._values[name] = type(self._values[name])(value)
        self._dirty = True

    def setup_experiment(self, start_time, stop_time, tolerance):
        if self._state != INSTANTIATED:
            return self._error(f"fmi2SetupExperiment in state {self._state}: only after "
                               f"fmi2Instantiate or fmi2Reset (ignored)")
        start = float(start_time)
        stop = None if stop_time is None else float(stop_time)
        if not math.isfinite(start):
            return self._error(f"fmi2SetupExperiment: startTime {start!r} is not finite",
                               latch=True)
        if stop is not None and not stop > start:
            return self._error(f"fmi2SetupExperiment: stopTime {stop!r} s is not after "
                               f"startTime {start!r} s", latch=True)
        self._start = start
        self._span = None if stop is None else stop - start      # inf: runs until stopped
        self._setup = True
        self._dirty = True

    def enter_initialization_mode(self):
        if self._state != INSTANTIATED or not self._setup:
            return self._error(f"fmi2EnterInitializationMode in state {self._state}"
                               + ("" if self._state != INSTANTIATED else
                                  " before fmi2SetupExperiment"), latch=True)
        self._state = INITIALIZATION

    def exit_initialization_mode(self):
        if self._state != INITIALIZATION:
            return self._error(f"fmi2ExitInitializationMode in state {self._state}", latch=True)
        if self._dirty:
            self._build()
        if self._state == INITIALIZATION:
            self._state = STEPPING

    def terminate(self):
        if self._state != ERROR:
            self._state = TERMINATED

    def do_step(self, current_time, step_size):
        try:
            return self._do_step(current_time, step_size)
        except Exception as e:       # noqa: BLE001 - pythonfmu would make it fmi2Fatal
            self._error(f"doStep: {type(e).__name__}: {e}", latch=True)
            return self._discard(f"doStep refused: {self._failed}")

    def _do_step(self, current_time, step_size) -> bool:
        if self._state != STEPPING:
            why = {ERROR: f"the instance is in the error state ({self._failed}): call fmi2Reset",
                   TERMINATED: "after fmi2Terminate"}.get(
                self._state, f"in state {self._state}: call fmi2SetupExperiment, "
                             "fmi2EnterInitializationMode and fmi2ExitInitializationMode first "
                             "(after fmi2Reset too)")
            return self._discard(f"doStep refused: {why}")
        h, t = float(step_size), float(current_time)
        if not (math.isfinite(h) and h > 0.0):
            return self._discard(f"doStep refused: step size {h!r} s is not a finite number > 0")
        n = round(h / self.dt)
        if n < 1 or abs(n * self.dt - h) > TIME_TOL * self.dt * n:
            return self._discard(f"doStep refused: step size {h!r} s is not a whole number of "
                                 f"physics steps of {self.dt!r} s")
        tw = self._twin
        now = self._start + tw.time
        if not abs(t - now) <= TIME_TOL * self.dt * max(1.0, self._i):
            return self._discard(f"doStep refused: currentCommunicationPoint {t!r} s is not the "
                                 f"slave's time {now!r} s")
        if self._loop.status != "ok":
            return self._discard(f"doStep refused: the twin diverged: {self._loop.message}")
        if tw.done or (tw.n_steps is not None and self._i + n > tw.n_steps):
            return self._discard(f"doStep refused: a step of {h!r} s from t = {now:.6g} s goes "
                                 f"past the stop time ({self._start + tw.n_steps * self.dt:.6g}"
                                 f" s)")
        self._advance(n)
        if self._loop.status != "ok":
            return self._discard(f"the twin diverged: {self._loop.message}")
        return True

    def _advance(self, n: int) -> None:
        """n physics steps with the inputs held (and the embedded controller at its instants)."""
        tw = self._twin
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

    # -- the twin ------------------------------------------------------------------------------
    def _build(self):
        """The twin of the parameters as set, at its initial state (and the controller); a
        failure (a parameter the twin refuses, a package the host lacks) is logged and puts
        the instance in the error state."""
        try:
            self._build_twin()
        except ImportError as e:
            self._error(f"the FMU needs {HOST_NEEDS} in the Python that runs it "
                        f"({sys.executable}, Python {sys.version.split()[0]}): {e}", latch=True)
        except Exception as e:       # noqa: BLE001 - pythonfmu would make it fmi2Fatal
            self._error(f"the twin cannot be built from these parameters: "
                        f"{type(e).__name__}: {e}", latch=True)

    def _build_twin(self):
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
        duration = math.inf if math.isinf(span) else \
            max(1, math.ceil(span / self.dt - TIME_TOL)) * self.dt
        d.update(plant=plant, sensors=sensors, disturbance={"kind": "none"})
        d.pop("expect", None)
        d["metrics"] = {**d.get("metrics", {}), "settle_time": 0.0}
        d["sim"] = {**d["sim"], "duration": duration}
        self._loop = loop = ClosedLoop.of(prepare(as_scenario(d)))
        self._twin = loop.twin
        obs = loop.reset()
        if self.with_controller:
            loop.setpoint = float(self.x_d)
        self._i = 0
        self.theta, self.theta_dot = obs.theta, obs.theta_dot
        self.theta_meas = loop.measured_angle
        self.mode = int(obs.mode)
        self._dirty = False
