"""The steppable plant: reset, hold a motor torque over physics steps, read the state and rows.

:class:`Twin` is the A-axis of a scenario (its compiled plant and its task) and nothing of the
drive: what a control period does (the controller, the encoder, saturation, the setpoint) is
:class:`twin.core.loop.ClosedLoop`'s, which every face drives. A hold is ``n`` physics steps of
MuJoCo (RK4) with the torque constant (zero-order hold) through the lossy worm-gear mesh.

Per physics step the only Python work is one call of the power-flow rule
(``WormGear.mode``: a few float operations; the gains are written into the model only when
the mode changes), the check after the step, and storing the state into preallocated lists.
When a step carries θ̇ or the mesh torque through zero, or θ onto an end of the range, it is
redone in sub-steps that end exactly at the event (:mod:`twin.core.events`).
"""

from __future__ import annotations

import math
from math import cos
from typing import NamedTuple

import mujoco
import numpy as np

from twin.core import belt_step, mujoco_warnings
from twin.core.events import step_with_events
from twin.core.plant import Plant
from twin.core.result import per_row
from twin.core.scenario import Scenario, as_scenario
from twin.core.task import Task
from twin.core.wormgear import STUCK
from twin.errors import PlantError, ScenarioError

WINDOW_PERIODS = 2000   # control periods a twin holds at most before flushing (20 s at 0.01 s)
THETA_MAX = 1e3     # rad: beyond this (or non-finite) the run has diverged
OMEGA_MAX = 1e3     # rad/s

_new = tuple.__new__


class PlantState(NamedTuple):
    """The true state after a hold."""

    t: float                  # s
    theta: float              # rad, A-axis angle
    theta_dot: float          # rad/s
    mode: int                 # mesh mode of the last physics step (twin.core.wormgear.MODE_NAMES)
    motor_velocity: float | None = None   # rad/s, motor shaft (a compliant plant); None: rigid


def build_plant(sc: Scenario, reuse: Plant | None = None) -> Plant:
    """The scenario's compiled plant (on ``reuse``'s model and data when it can, see Plant);
    ScenarioError (bad input) if its values break the model."""
    try:
        return Plant(sc.plant, reuse=reuse)
    except PlantError as e:
        raise ScenarioError(e.key, e.why, sc.source) from None
    except ValueError as e:
        raise ScenarioError("plant", str(e), sc.source) from None


class Twin:
    """One A-axis: a scenario's plant and task, stepped one hold at a time.

    ``Twin(scenario)`` takes a Scenario, a parsed dict or a path (as ``simulate``); ``plant``
    reuses an already compiled :class:`twin.core.plant.Plant` of that scenario. ``reset()``
    must be called before the first ``step``. ``done`` is true once the scenario's duration
    is reached or the run has diverged (``status``, ``message``).
    """

    def __init__(self, scenario, plant=None):
        mujoco_warnings.hear()
        sc = as_scenario(scenario)
        self.scenario = sc
        self.plant = plant if plant is not None else build_plant(sc)
        self.task = Task.of(sc)
        sim = sc.sim
        self.dt_physics, self.dt_control, self.n_sub = sim.dt_physics, sim.dt_control, sim.n_sub
        # The twin holds one window of rows at a time, at most WINDOW_PERIODS control periods
        # (flush() hands a full one on): a long run's memory does not grow with its length.
        # sim.duration = inf: a twin that runs until stopped.
        self.unbounded = math.isinf(sim.duration)
        if self.unbounded:
            self.n_steps = self.n_control = None
            K = WINDOW_PERIODS
            N = K * self.n_sub
        else:
            self.n_steps = sim.n_steps
            self.n_control = -(-self.n_steps // self.n_sub)
            K = min(self.n_control, WINDOW_PERIODS)
            N = min(self.n_steps, K * self.n_sub)
        self.windowed = self.unbounded or N < self.n_steps   # more than one window
        self._N, self._K = N, K          # rows and control periods of one window
        self._i0 = self._k0 = 0          # physics steps and periods before the window
        self._xd, self._xdd, self._xddd, self._cutl = [], [], [], []
        self._window(0, 0)
        self._has_cut = (sc.disturbance.kind != "none") if self.windowed else \
            bool(np.any(self.cut))
        # the A-axis range as a rigid end stop (plant.joint_limit), else unbounded
        self.range = self.plant.joint_range if sc.plant.joint_limit else (-math.inf, math.inf)
        belt = self.plant.belt       # a compliant belt ([plant] belt_stiffness), else None
        self._gear = self.plant.gear if belt is None else belt.gear
        if belt is not None:
            belt_step.check_step(self.plant, self.dt_physics, sc.source)
        self._ready = False
        self.done = True            # until reset()
        self.status, self.message = "ok", ""

    def _window(self, i0: int, k0: int) -> None:
        """The profiles of the window that starts after i0 physics steps (k0 periods)."""
        N, K = self._N, self._K
        self._i0, self._k0 = i0, k0
        # the rows of this window the run reaches (fewer than N in a bounded run's last one)
        self._end = N if self.unbounded else min(N, self.n_steps - i0)
        self.t_rows = (i0 + np.arange(N + 1)) * self.dt_physics
        self.t_control = (k0 + np.arange(K)) * self.dt_control
        # Python floats for the controller: arithmetic on numpy scalars is several times slower
        xd, xdd, xddd = self.task.setpoint((k0 + np.arange(K + 1)) * self.dt_control)
        self._xd[:], self._xdd[:], self._xddd[:] = xd.tolist(), xdd.tolist(), xddd.tolist()
        self.cut = self.task.cutting_torque(self.t_rows)
        self._cutl[:] = self.cut.tolist()      # in place: the step loop holds this list

    # -- the interface -------------------------------------------------------------------------
    def reset(self, x0=None) -> PlantState:
        """Start again at t = 0 from ``x0`` = (θ rad, θ̇ rad/s), default the scenario's, the
        belt relaxed; on a compliant plant x0 may also be (θ, θ̇, φ_m rad, φ̇_m rad/s), the
        motor's angle and speed (the belt's twist φ_m − i_b i_wg θ)."""
        x0 = self.scenario.sim.x0 if x0 is None else x0
        motor = None
        if len(x0) == 4:
            if self.plant.belt is None:
                raise ValueError("a motor angle and speed in x0 need a compliant plant "
                                 "([plant] belt_stiffness)")
            motor = (float(x0[2]), float(x0[3]))
        th0, w0 = float(x0[0]), float(x0[1])
        plant = self.plant
        plant.model.opt.timestep = self.dt_physics
        plant.reset(th0, w0, motor)
        if self._i0 or self._k0:
            self._window(0, 0)
        N = self._N
        # Python lists: a store is ~35 ns against ~170 ns into a numpy array.
        self._TH = [0.0] * (N + 1)
        self._W = [0.0] * (N + 1)
        self._MODE = [0] * (N + 1)
        if plant.belt is not None:     # the motor's angle and velocity per row
            self._PHM, self._WM = [0.0] * (N + 1), [0.0] * (N + 1)
        self._TAU: list[float] = []    # per hold: the torque held (Nm)
        self._HOLD: list[int] = []     # per hold: its first physics row
        self._i = 0                    # physics steps done (in this window)
        self.status, self.message = "ok", ""
        d = plant.data
        self._warned, self._calm = d.warning.number, bytes(d.warning.number.nbytes)
        self._th, self._w = d.qpos.item(plant.qadr), d.qvel.item(plant.dof)
        self._cth = cos(self._th)
        self._steps = self._stepper() if plant.belt is None else self._belt_stepper()
        self._hold = self._holder()
        self._ready = True
        self.done = N <= 0
        return self.observe()

    def step(self, tau_m: float, tau_cut: float | None = None, n: int | None = None
             ) -> PlantState:
        """Hold the motor torque ``tau_m`` (Nm, as given: saturation is the loop's) for ``n``
        physics steps (default one control period, ``n_sub``), fewer if the run ends first.

        ``tau_cut`` (Nm), when given, is the cutting torque on the gear over this hold in
        place of the scenario's (an input from outside, as the FMU's). A state leaving
        |θ| < THETA_MAX, |θ̇| < OMEGA_MAX, or a warning of MuJoCo, ends the run as diverged.
        """
        if self.done:
            raise RuntimeError(f"the run is over ({self.status}): call reset()"
                               if self._ready else "Twin.step() before reset()")
        tau = float(tau_m)
        if not math.isfinite(tau):
            raise ValueError(f"the motor torque must be finite, got {tau}")
        self._hold(tau, tau_cut, n)
        return self.observe()

    def holder(self):
        """``step`` without its checks, for a caller that has made them (the closed loop):
        ``hold(tau, tau_cut=None, n=None) -> (θ, θ̇)`` holds ``tau``, a finite float (Nm), as
        ``step`` does, on a run that is not done. Valid until the next ``reset``."""
        return self._hold

    def _holder(self):
        """The hold of ``step`` with what it reads bound once (built at reset)."""
        steps, TAU, HOLD = self._steps, self._TAU, self._HOLD
        warned, calm = self._warned, self._calm
        n_sub, unbounded, n_steps = self.n_sub, self.unbounded, self.n_steps

        def hold(tau, tau_cut=None, n=None):
            if self._i >= self._N:   # an unbounded run's window is full, nobody took it: drop it
                self.flush()
            i = self._i
            n = n_sub if n is None else int(n)
            left = self._end - i
            if n > left:
                n = left
            TAU.append(tau)
            HOLD.append(i)
            if tau_cut is not None:
                self._hold_cut(i, n, float(tau_cut))
            i, th, w, cth = steps(tau, i, n, self._has_cut, self._th, self._w, self._cth)
            self._i, self._th, self._w, self._cth = i, th, w, cth
            if warned.tobytes() != calm or not (abs(w) < OMEGA_MAX and abs(th) < THETA_MAX):
                self._diverged(th, w)
            elif not unbounded:
                self.done = self._i0 + i >= n_steps
            return th, w

        return hold

    def _diverged(self, th: float, w: float) -> None:
        """End the run as diverged: MuJoCo warned (it discards a bad input or resets a bad
        state: what follows would not be the plant's), or the state left the bounds."""
        t = self.time
        self.status = "diverged"
        self.message = mujoco_warnings.complaint(self._warned, t) if self._warned.tobytes() != self._calm \
            else (f"state left the bounds at t = {t:.4f} s "
                  f"(θ = {th:.4g} rad, θ̇ = {w:.4g} rad/s)")
        self.done = True

    def _stepper(self):
        """The per-step loop, with everything it reads bound once (closure cells read as
        fast as locals): ``steps(tau, i, n, has_cut, th, w, cth) -> (i, th, w, cth)`` runs n
        physics steps from row i holding the motor torque tau."""
        plant = self.plant
        m, d = plant.model, plant.data
        qpos, qvel, ctrl = d.qpos, d.qvel, d.ctrl
        qa, va, imotor, icut = plant.qadr, plant.dof, plant.i_motor, plant.i_cut
        der = plant.derived
        mgd, visc, i_b, dt = der.mgd, der.viscous, der.i_b, self.dt_physics
        rule, rest, set_mode, mj_step = plant.gear.mode, self._rest_mode, plant.set_mode, \
            mujoco.mj_step
        lo, hi = self.range
        cutl, TH, W, MODE = self._cutl, self._TH, self._W, self._MODE

        def steps(tau, i, n, has_cut, th, w, cth):
            ctrl[imotor] = tau
            tb = i_b * tau
            i_end = i + n
            i0 = self._i0
            cur = plant.mode
            known = False   # the mode for (th, w) is known from the check after the last step
            c = 0.0
            while i < i_end:
                if has_cut:
                    c = cutl[i]
                    ctrl[icut] = c
                    known = False
                if not known:
                    tlt = mgd * cth + c - visc * w          # τ_lt, as load_torque()
                    mode, sigma = rest(th, tb, tlt) if w == 0.0 else rule(w, tb, tlt)
                    if mode != cur:
                        set_mode(mode)
                        cur = mode
                TH[i] = th; W[i] = w; MODE[i] = mode
                mj_step(m, d)
                if mode == STUCK:
                    qpos[qa] = th       # exactly at rest (gravity of balanced parts cancels
                    qvel[va] = 0.0      # only to rounding)
                    known = True        # the same state and inputs: stuck again
                else:
                    th1, w1 = qpos.item(qa), qvel.item(va)
                    cth1 = cos(th1)
                    # An event inside the step (θ̇ through zero, θ onto an end, or the mesh
                    # torque through zero: the mesh changes between fwd and back) is redone
                    # exactly from the saved state; otherwise the rule at the new state gives
                    # this mode again.
                    if w1 * sigma <= 0.0 or not lo <= th1 <= hi or \
                            rule(w1, tb, mgd * cth1 + c - visc * w1)[0] != mode:
                        step_with_events(plant, th, w, (i0 + i) * dt, dt, tb, c, rest, lo, hi)
                        th1, w1 = qpos.item(qa), qvel.item(va)
                        cth1 = cos(th1)
                        cur = plant.mode
                        known = False
                    else:
                        known = True
                    th, w, cth = th1, w1, cth1
                i += 1
            return i, th, w, cth

        return steps

    def _belt_stepper(self):
        """The per-step loop of a compliant plant (twin.core.belt_step): the same signature
        as ``_stepper``'s, the motor's angle and velocity kept per row too."""
        plant = self.plant
        stepper = belt_step.BeltStepper(plant, self.dt_physics, self._rest_mode, *self.range)
        ctrl, imotor, icut = plant.data.ctrl, plant.i_motor, plant.i_cut
        cutl, TH, W, MODE, PHM, WM = self._cutl, self._TH, self._W, self._MODE, self._PHM, \
            self._WM
        state, step = stepper.state, stepper.step

        def steps(tau, i, n, has_cut, th, w, cth):
            ctrl[imotor] = tau
            i_end = i + n
            c = 0.0
            while i < i_end:
                if has_cut:
                    c = cutl[i]
                    ctrl[icut] = c
                TH[i], W[i], PHM[i], WM[i] = state()
                MODE[i] = step(c)
                i += 1
            th, w = state()[:2]
            return i, th, w, cos(th)

        return steps

    def flush(self) -> None:
        """Drop the rows held so far (an unbounded run: whoever keeps them takes
        ``history()`` first, as runner.run's ``sink`` does); the current state becomes the
        first row of the next window. Memory stays bounded however long the run goes."""
        if not self.windowed:
            raise RuntimeError("only a twin of more than one window (a run longer than "
                               f"{WINDOW_PERIODS} control periods, or unbounded) flushes its rows")
        i = self._i0 + self._i
        self._window(i, i // self.n_sub)
        self._i = 0
        self._TAU.clear()
        self._HOLD.clear()

    def observe(self) -> PlantState:
        """The true state now."""
        plant = self.plant
        belt = plant.belt
        t = (self._i0 + self._i) * self.dt_physics
        # tuple.__new__: PlantState's own __new__ is a Python function, this runs every period
        return _new(PlantState, (t, self._th, self._w, plant.mode, None if belt is None else
                                 plant.data.qvel.item(belt.dof)))

    def load_torque(self, theta, theta_dot, cut=0.0):
        """τ_lt = m g d cos θ + τ_cut − b θ̇ (Nm): the torque on the gear (vectorised)."""
        der = self.plant.derived
        return der.mgd * np.cos(theta) + cut - der.viscous * theta_dot

    def reference(self, k: int) -> tuple[float, float, float]:
        """(x_d rad, ẋ_d rad/s, ẍ_d rad/s²) at control instant k (of the current window)."""
        j = k - self._k0
        return self._xd[j], self._xdd[j], self._xddd[j]

    def end(self, status: str, message: str) -> None:
        """End the run here with ``status`` (e.g. "diverged": a command that is not finite)."""
        self.status, self.message, self.done = status, message, True

    @property
    def applied_torque(self) -> float:
        """The motor torque of the last hold (Nm; 0 before the first)."""
        return self._TAU[-1] if self._TAU else 0.0

    @property
    def window_periods(self) -> int:
        """Control periods one window holds (the whole run when the duration is finite)."""
        return self._K

    @property
    def time(self) -> float:
        """Simulated time of the current state (s)."""
        return (self._i0 + self._i) * self.dt_physics

    @property
    def steps_done(self) -> int:
        """Physics steps done since reset."""
        return self._i0 + self._i

    @property
    def state(self) -> tuple[float, float, int]:
        """(θ rad, θ̇ rad/s, mode) now."""
        return self._th, self._w, self.plant.mode

    def rows(self) -> dict[str, np.ndarray]:
        """The physics-step rows of the last hold (for logging): the state at the start of each
        physics step with the torque and mode applied on it."""
        a = self._HOLD[-1] if self._HOLD else 0
        b = self._i
        return {"t": self.t_rows[a:b].copy(), "theta": np.array(self._TH[a:b]),
                "theta_dot": np.array(self._W[a:b]),
                "tau_m": np.full(b - a, self.applied_torque),
                "mode": np.array(self._MODE[a:b], dtype=np.int8)}

    # -- internals -----------------------------------------------------------------------------
    def _hold_cut(self, i: int, n: int, c: float) -> None:
        """The cutting torque c (Nm) on the n physics steps from row i (the last hold of the
        window also on its final row, for history)."""
        N = self._end                # rows of the window
        j = i + n if i + n < N else N + 1
        self._cutl[i:j] = [c] * (j - i)      # the same list object the step loop reads
        self.cut[i:j] = c
        self._has_cut = True

    def _rest_mode(self, th: float, tb: float, tlt: float) -> tuple[int, int]:
        """The power-flow rule at rest, and the end stop: pushed against it, the axis stays."""
        mode, sigma = self._gear.mode(0.0, tb, tlt)
        lo, hi = self.range
        if (sigma > 0 and th >= hi) or (sigma < 0 and th <= lo):
            return STUCK, 0
        return mode, sigma

    # -- the whole run -------------------------------------------------------------------------
    def history(self) -> dict[str, np.ndarray]:
        """Every physics row of the window so far (t_0 … t_i): the plant's columns of a Result.

        The final row holds the current state with the last torque repeated; its mode comes
        from its own state by the same rule as every step.
        """
        plant = self.plant
        gear, der = self._gear, plant.derived
        n = self._i
        th, w = self._th, self._w
        TH = self._TH[:n + 1]
        W = self._W[:n + 1]
        TH[n], W[n] = th, w
        TH, W = np.asarray(TH), np.asarray(W)
        TAU = self.held(n + 1)
        TLT = self.load_torque(TH, W, self.cut[:n + 1] if self._has_cut else 0.0)
        MODE = np.asarray(self._MODE[:n + 1], dtype=np.int8)
        motor = {}
        if plant.belt is None:
            TB = der.i_b * TAU
        else:          # behind the belt the worm's torque is i_b τ_s, a state
            PHM, WM = self._PHM[:n + 1], self._WM[:n + 1]
            PHM[n], WM[n] = plant.data.qpos.item(plant.belt.qadr), \
                plant.data.qvel.item(plant.belt.dof)
            PHM, WM = np.asarray(PHM), np.asarray(WM)
            TB = der.i_b * plant.belt.belt_torque(TH, W, PHM, WM)
            motor = {"motor_angle": PHM, "motor_velocity": WM}
        tb_n = float(TB[n])
        MODE[n] = (self._rest_mode(th, tb_n, TLT[n]) if w == 0.0 else
                   gear.mode(w, tb_n, TLT[n]))[0]
        t = self.t_rows[:n + 1]
        ref, ref_dot, _ = self.task.setpoint(t)
        return {"t": t, "theta": TH, "theta_dot": W, "theta_ref": ref, "theta_ref_dot": ref_dot,
                "tau_m": TAU, "mode": MODE, "tau_load": TLT,
                "p_loss": gear.loss_power(MODE, W, TB, TLT), **motor}

    def held(self, rows: int) -> np.ndarray:
        """The torque held on each of the first ``rows`` physics rows of the window (Nm); rows
        past the last hold repeat its torque (0 before any)."""
        return per_row(self._TAU, self._HOLD, rows, 0.0)

