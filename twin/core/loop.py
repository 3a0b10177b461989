"""The closed loop: what one control period does, in one place.

A period starts at a control instant: the encoder samples θ and estimates θ̇, the task gives
the reference (or a setpoint written from outside replaces it), the controller is called (a
controller that raises, or returns something that is not a torque, ends the run as
``controller_failed``; a torque that is not finite ends it as ``diverged``), the torque is
saturated by the torque limit and held over the period's physics steps (zero-order hold) on
the plant (:class:`twin.core.twin.Twin`), and the period's rows are kept: the command, the
encoder value it was based on, the controller's signals.

Every face drives this object: the batch runner (``run``), live and real-time runs (its
observer), the OPC UA server (``step`` with the controller or a torque from a client), the FMU
(``advance``: any whole number of physics steps), the Gymnasium environment and the benchmark.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import time
from math import isfinite
from typing import NamedTuple

import numpy as np

from twin.core.result import MOTOR_COLUMNS, Result, per_row
from twin.core.sensors import Encoder
from twin.core.twin import Twin
from twin.errors import ScenarioError

CONTROLLER_FAILED = "controller_failed"   # Result.status when the controller broke
_new = tuple.__new__


class Observation(NamedTuple):
    """What a control instant shows: the controller's view and the true state."""

    t: float                  # s, the control instant
    measurement: object       # controllers.Measurement: encoder θ, velocity estimate, x_d, ẋ_d, ẍ_d
    theta: float              # rad, true A-axis angle
    theta_dot: float          # rad/s, true
    mode: int                 # mesh mode of the last physics step (twin.core.wormgear.MODE_NAMES)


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


class ClosedLoop:
    """A prepared scenario's controller closing the loop over its twin, a period at a time.

    ``ClosedLoop.of(prep)`` closes the loop of a :class:`twin.core.runner.Prepared`
    (scenario, plant, controller); ``ClosedLoop(twin)`` without a controller takes its
    torques from outside (``step(tau)``). ``reset()`` starts a run; ``step()`` runs one control period
    with the controller, ``step(tau)`` with a torque from outside (Nm, saturated as the
    controller's); ``advance(n)`` runs n physics steps (the controller called at each control
    instant reached); ``run()`` is the whole batch run; ``result()`` the Result so far.
    ``setpoint`` (rad), when not None, replaces the task's reference for the controller (its
    derivatives 0). ``done``, ``status`` ("ok", "diverged", "controller_failed"), ``message``.
    """

    def __init__(self, twin: Twin, controller=None, controller_params: dict | None = None):
        from controllers import Measurement
        self._M = Measurement
        self.twin = tw = twin
        self.controller = ctrl = controller if controller is not None else _NoController()
        self.controller_params = dict(controller_params or {})
        self.signal_names = names = tuple(getattr(ctrl, "signals", ()) or ())
        self._internals = getattr(ctrl, "internals", None) if names else None
        self._nan_row = (math.nan,) * len(names)
        self.torque_limit = tw.plant.derived.torque_limit     # Nm (math.inf: unlimited)
        s = tw.scenario.sensors
        self.encoder = Encoder(s.encoder_step_deg, s.velocity, tw.dt_control)
        self._window = tw.window_periods
        self.setpoint: float | None = None
        self.failed: ControllerFailed | None = None
        self.obs: Observation | None = None
        self.command = 0.0           # Nm, the last command as given (before saturation)

    @classmethod
    def of(cls, prep) -> "ClosedLoop":
        """The loop of a prepared scenario (its plant compiled once, its controller)."""
        return cls(Twin(prep.scenario, prep.plant), prep.controller, prep.controller_params)

    # -- a run ---------------------------------------------------------------------------------
    def reset(self, x0=None) -> Observation:
        """Start again at t = 0 (``x0`` = (θ, θ̇), default the scenario's); the controller is
        reset too (a controller whose reset raises fails the run at once)."""
        self.twin.reset(x0)
        self.encoder.reset()
        self._k = 0                    # control periods done (in this window)
        self._THM: list[float] = []    # per period: the encoder value its command was based on
        self._TCMD: list[float] = []   # per period: the command as given
        self._SIG: list = []           # per period: the controller's signals
        self.failed = None
        self.command = 0.0
        self._decide, self._period, self._instant = self._parts()
        self.obs = self._observe()
        try:
            self.controller.reset()
        except (Exception, SystemExit) as e:
            self.failed = ControllerFailed(self.controller, 0.0, "reset(): " + _why(e))
        return self.obs

    @property
    def done(self) -> bool:
        return self.failed is not None or self.twin.done

    @property
    def status(self) -> str:
        return CONTROLLER_FAILED if self.failed is not None else self.twin.status

    @property
    def message(self) -> str:
        return str(self.failed) if self.failed is not None else self.twin.message

    @property
    def applied_torque(self) -> float:
        """The torque held on the plant now (Nm, saturated)."""
        return self.twin.applied_torque

    def step(self, command: float | None = None, tau_cut: float | None = None) -> Observation:
        """One control period: the controller's torque (or ``command``, Nm) held over it."""
        tw = self.twin
        if self.failed is not None or tw.done:
            raise RuntimeError(f"the run is over ({self.status}): call reset()")
        if self._k >= self._window and tw.windowed:
            self.flush()      # a full window nobody took (a run driven by hand): drop it
        return self._period(command, tau_cut)

    def advance(self, n: int, command: float | None = None, tau_cut: float | None = None
                ) -> Observation:
        """``n`` physics steps (fewer once the run is done). At each control instant reached
        a new period starts (the controller's command, or ``command``); ``command`` given is
        held from now on (an input from outside, changed between calls). The observation is
        that of the last control instant, with the true state now."""
        tw, nsub = self.twin, self.twin.n_sub
        left = int(n)
        while left > 0 and not self.done:
            into = tw.steps_done % nsub
            if into == 0:
                if self._k >= self._window and tw.windowed:
                    self.flush()      # a full window nobody took: drop it
                if not self._decide(command):
                    break
            elif command is not None:
                self._tau = self._saturate(float(command))
            chunk = min(nsub - into, left)
            tw.step(self._tau, tau_cut, chunk)
            left -= chunk
            if tw.steps_done % nsub == 0 or tw.done:
                self._k += 1
                self.obs = self._observe()
        st = tw.observe()
        return self.obs._replace(theta=st.theta, theta_dot=st.theta_dot, mode=st.mode)

    @property
    def measured_angle(self) -> float:
        """The encoder's angle of the state now (rad)."""
        return self.encoder.quantize(self.twin.state[0])

    # -- one period's parts --------------------------------------------------------------------
    def _parts(self):
        """The period, built at reset with everything it reads bound once (closure cells read
        as fast as locals; this runs every control period): ``decide(command) -> bool``, the
        torque of the period starting now (``self._tau``; False if the run ended),
        ``period(command, tau_cut) -> Observation``: decide, hold it on the twin, observe, and
        ``instant(θ, θ̇, k) -> Observation`` at control instant k."""
        tw = self.twin
        hold, enc, ctrl, internals = tw.holder(), self.encoder, self.controller, self._internals
        names, nan_row, M = self.signal_names, self._nan_row, self._M
        push_thm, push_cmd, push_sig = self._THM.append, self._TCMD.append, self._SIG.append
        lim, nsub, dtc, reference = self.torque_limit, tw.n_sub, tw.dt_control, tw.reference
        plant = tw.plant
        qvel, motor = plant.data.qvel, None if plant.belt is None else plant.belt.dof

        def decide(command) -> bool:
            obs = self.obs
            m = obs[1]                     # the measurement
            if command is None:
                sp = self.setpoint
                if sp is not None:
                    m = M(m.theta, m.theta_dot, sp, 0.0, 0.0, m.motor_velocity)
                try:   # zero-cost unless it raises (CPython 3.11)
                    u = ctrl(obs[0], m)
                    tau = u if type(u) is float else as_torque(u)
                    if internals is not None:
                        row = internals()
                        if len(row) != len(names):
                            raise ValueError(f"internals() returned {len(row)} values for the "
                                             f"{len(names)} signals {', '.join(names)}")
                        push_sig(row)
                except (Exception, SystemExit) as e:
                    self.failed = ControllerFailed(ctrl, obs.t, _why(e))
                    return False
            else:
                tau = float(command)
                if internals is not None:
                    push_sig(nan_row)
            self.command = tau
            push_cmd(tau)
            if not isfinite(tau):
                tw.end("diverged", f"controller returned {tau} at t = {obs.t:.4f} s")
                return False
            push_thm(m[0])
            self._tau = lim if tau > lim else (-lim if tau < -lim else tau)   # saturation
            return True

        def instant(th: float, w: float, k: int) -> Observation:
            """The observation at control instant k of the state (θ, θ̇) now: the encoder
            samples once per instant."""
            thm, wm = enc(th, w)
            xd, xdd, xddd = reference(k)
            # tuple.__new__: the named tuples' own __new__ is a Python function
            return _new(Observation, (k * dtc, _new(M, (
                thm, wm, xd, xdd, xddd, None if motor is None else qvel.item(motor))),
                th, w, plant.mode))

        def period(command=None, tau_cut=None) -> Observation:
            if decide(command):
                th, w = hold(self._tau, tau_cut)
                self._k += 1
                i = tw.steps_done
                self.obs = instant(th, w, i // nsub) if tw.status == "ok" and not i % nsub \
                    else self._observe()        # diverged, or ended inside the period
            return self.obs

        return decide, period, instant

    def _saturate(self, tau: float) -> float:
        lim = self.torque_limit
        return lim if tau > lim else (-lim if tau < -lim else tau)

    def _observe(self) -> Observation:
        """The observation now: at a control instant ``instant``'s; at the end of a run whose
        duration ends inside a period, at the end time; after the run diverged, the last
        measurement with the true state."""
        tw = self.twin
        t, theta, theta_dot, mode, motor_velocity = tw.observe()   # the plant's state now
        if tw.status != "ok" and self.obs is not None:
            return self.obs._replace(t=t, theta=theta, theta_dot=theta_dot)
        i, nsub = tw.steps_done, tw.n_sub
        if i % nsub == 0:
            return self._instant(theta, theta_dot, i // nsub)
        thm, wm = self.encoder(theta, theta_dot)
        xd, xdd, xddd = (float(a[0]) for a in tw.task.setpoint(np.array([t])))
        return Observation(t, self._M(thm, wm, xd, xdd, xddd, motor_velocity), theta,
                           theta_dot, mode)

    # -- the batch run -------------------------------------------------------------------------
    def run(self, progress=None, observer=None, sink=None) -> Result:
        """The whole run from reset; its Result.

        ``progress(fraction)`` is called now and then with the simulated fraction done.
        ``observer(twin, obs, tau, signals)``, if given, is called after every control period
        (``obs`` what the controller saw, ``tau`` its command, ``signals`` its internal
        signals or None); a true return ends the run there, with status "interrupted".
        Every full window of rows (``Twin.window_periods``) is handed to ``sink(partial
        Result)`` and dropped, so memory stays bounded however long the run; the Result
        returned then holds the last window. Without a sink a bounded run's windows are
        joined into one Result. An unbounded scenario (``sim.duration = inf``) runs until the
        observer stops it (or it diverges).
        """
        tw = self.twin
        if tw.unbounded and observer is None:
            raise ScenarioError("sim.duration", "inf runs until stopped: only a live run can "
                                "(a-axis run --realtime, or an observer that stops it)",
                                tw.scenario.source)
        K = tw.n_control
        if K is None:                   # unbounded: no fraction to report
            progress = None
        every = max((K or 1) // 20, 1)
        window = tw.window_periods if tw.windowed else 0
        parts = []                      # a bounded run's full windows, when nobody takes them
        SIG = None
        t_wall = time.perf_counter()
        self.reset()
        step = self._period        # the guards of step() are this loop's own condition
        stopped = False
        k = 0
        next_progress = 0 if progress is not None else -1   # the period to report after
        while self.failed is None and not tw.done:
            seen = self.obs
            step()
            if self.failed is not None:
                break
            k += 1
            if k - 1 == next_progress:
                progress((k - 1) / K)
                next_progress += every
            if observer is not None:
                SIG = self._SIG
                if observer(tw, seen, self.command, SIG[-1] if self._internals and SIG
                            else None):
                    stopped = True
                    break
            if window and k % window == 0 and not tw.done:   # a full window
                part = self.result(time.perf_counter() - t_wall)
                if sink is not None:
                    sink(part)
                elif not tw.unbounded:
                    parts.append(part)
                self.flush()
        result = self.result(time.perf_counter() - t_wall)
        if parts:
            result = joined(parts + [result])
        if progress is not None:
            progress(1.0)
        if stopped and result.status == "ok":
            result.status = "interrupted"
            result.message = f"stopped at t = {result.duration:.4f} s"
        return result

    def _measured_rows(self, theta: np.ndarray) -> np.ndarray:
        """Per physics row, the encoder value the period's command was based on; the final
        row the encoder's reading of the state at the end."""
        n, nsub = len(theta), self.twin.n_sub
        if self._THM:
            THM = per_row(self._THM, range(0, nsub * len(self._THM), nsub), n, math.nan)
        else:
            THM = theta.copy()
        th = theta[-1]
        THM[-1] = self.encoder.quantize(th) if math.isfinite(th) else th
        return THM

    def flush(self) -> None:
        """Drop the rows held so far (an unbounded run's full window; see Twin.flush)."""
        self.twin.flush()
        self._k = 0
        self._THM.clear()
        self._TCMD.clear()
        self._SIG.clear()

    def result(self, wall: float = 0.0) -> Result:
        """The Result of the run so far (of the current window when unbounded)."""
        tw = self.twin
        status, message = self.status, self.message
        h = tw.history()
        names, rows = self.signal_names, self._SIG
        try:
            SIG = np.asarray(rows, dtype=float).reshape(len(rows), len(names))
        except (TypeError, ValueError) as e:   # a signal that is not a number: keep what is
            j = _first_bad_row(rows)
            failed = self.failed or ControllerFailed(
                self.controller, float(tw.t_control[j]),
                f"internals() returned a non-number: {_why(e)}")
            status, message = CONTROLLER_FAILED, str(failed)
            rows = rows[:j]
            SIG = np.asarray(rows, dtype=float).reshape(len(rows), len(names))
        THM = self._measured_rows(h["theta"])
        units = tuple(getattr(self.controller, "units", ()) or ())
        k_done = len(self._THM)
        return Result(
            scenario=tw.scenario, t=h["t"], theta=h["theta"], theta_dot=h["theta_dot"],
            theta_ref=h["theta_ref"], theta_ref_dot=h["theta_ref_dot"], theta_meas=THM,
            tau_m=h["tau_m"], mode=h["mode"], tau_load=h["tau_load"], p_loss=h["p_loss"],
            t_control=tw.t_control[:len(rows) if names else k_done],
            signals={name: SIG[:, j] for j, name in enumerate(names)},
            signal_units=dict(zip(names, units)), tau_cmd=np.asarray(self._TCMD),
            status=status, message=message, wall_time_s=wall,
            derived=tw.plant.derived.as_dict(), plant=tw.plant,
            controller_params=self.controller_params, motor_angle=h.get("motor_angle"),
            motor_velocity=h.get("motor_velocity"))


ROW_FIELDS = ("t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_meas", "tau_m",
              "mode", "tau_load", "p_loss")


def joined(parts: list) -> Result:
    """One Result of consecutive windows of a run (each window's final row is the next one's
    first: it is kept once); the last window's status, message and wall time."""
    last = parts[-1]
    fields = ROW_FIELDS + (MOTOR_COLUMNS if last.motor_angle is not None else ())
    rows = {f: np.concatenate([getattr(p, f)[:-1] for p in parts[:-1]] + [getattr(last, f)])
            for f in fields}
    return dataclasses.replace(
        last, **rows, t_control=np.concatenate([p.t_control for p in parts]),
        tau_cmd=np.concatenate([p.tau_cmd for p in parts]),
        signals={k: np.concatenate([p.signals[k] for p in parts]) for k in last.signals})


class _NoController:
    """The controller of a loop driven from outside: every command is given to ``step``."""

    def reset(self) -> None:
        pass

    def __call__(self, t, m):
        raise RuntimeError("this loop has no controller: give step() the torque")


def _first_bad_row(rows: list) -> int:
    for j, row in enumerate(rows):
        try:
            [float(x) for x in row]
        except (TypeError, ValueError):
            return j
    return len(rows)
