"""The steppable twin: reset, command a motor torque, advance one control period, observe.

Everything that runs the plant is a loop over :class:`Twin`: ``simulate`` with a controller
object, the Gymnasium environment, live and real-time runs, the OPC UA server, the FMU and the
calibration. One control period is ``n_sub`` physics steps of MuJoCo (RK4) with the torque
held (zero-order hold), saturated by the torque limit, through the lossy worm-gear mesh.

Per physics step the only Python work is one call of the power-flow rule
(``WormGear.mode``: a few float operations; the gains are written into the model only when
the mode changes), the check after the step, and storing the state into preallocated lists.
When a step carries θ̇ or the mesh torque through zero, or θ onto an end of the range, it is
redone in sub-steps that end exactly at the event (``_step_with_events``): a stop taken a step
late would shift the whole trajectory.
"""

from __future__ import annotations

import math
from math import cos, isfinite
from typing import NamedTuple

import mujoco
import numpy as np

from twin.errors import PlantError, ScenarioError
from twin.core.plant import Plant
from twin.core.scenario import Scenario, as_scenario
from twin.core.sensors import Encoder
from twin.core.task import Task
from twin.core.wormgear import BACK, FWD, STUCK

WINDOW_PERIODS = 2000   # control periods an unbounded twin holds before flushing (20 s at 0.01 s)
THETA_MAX = 1e3     # rad: beyond this (or non-finite) the run has diverged
OMEGA_MAX = 1e3     # rad/s

_MUJOCO_SAID: list[str] = []   # MuJoCo's last warnings (its handler; see _hear_mujoco)


def _hear_mujoco() -> None:
    """Route MuJoCo's warnings here instead of its default handler, which writes
    MUJOCO_LOG.TXT into the current directory, unless the host program set its own."""
    if mujoco.get_mju_user_warning() is None:
        def heard(message: str) -> None:
            _MUJOCO_SAID.append(message)
            del _MUJOCO_SAID[:-4]
        mujoco.set_mju_user_warning(heard)


class Observation(NamedTuple):
    """What a control instant shows: the controller's view and the true state."""

    t: float                  # s, the control instant
    measurement: object       # controllers.Measurement: encoder θ, velocity estimate, x_d, ẋ_d, ẍ_d
    theta: float              # rad, true A-axis angle
    theta_dot: float          # rad/s, true
    mode: int                 # mesh mode of the last physics step (twin.core.wormgear.MODE_NAMES)


def build_plant(sc: Scenario) -> Plant:
    """The scenario's compiled plant; ScenarioError (bad input) if its values break the model."""
    try:
        return Plant(sc.plant)
    except PlantError as e:
        raise ScenarioError(e.key, e.why, sc.source) from None
    except ValueError as e:
        raise ScenarioError("plant", str(e), sc.source) from None


class Twin:
    """One A-axis: a scenario's plant, sensors and task, stepped one control period at a time.

    ``Twin(scenario)`` takes a Scenario, a parsed dict or a path (as ``simulate``); ``plant``
    reuses an already compiled :class:`twin.core.plant.Plant` of that scenario. ``reset()`` must be
    called before the first ``step``. ``done`` is true once the scenario's duration is reached
    or the run has diverged (``status``, ``message``).
    """

    def __init__(self, scenario, plant=None):
        _hear_mujoco()
        sc = as_scenario(scenario)
        self.scenario = sc
        self.plant = plant if plant is not None else build_plant(sc)
        self.task = Task.of(sc)
        sim = sc.sim
        self.dt, self.dt_control, self.n_sub = sim.dt_physics, sim.dt_control, sim.n_sub
        # sim.duration = inf: a twin that runs until stopped, holding one window of rows at a
        # time (flush() hands it on); else the whole run is one window
        self.unbounded = math.isinf(sim.duration)
        if self.unbounded:
            self.n_steps = self.n_control = None
            K = WINDOW_PERIODS
            N = K * self.n_sub
        else:
            self.n_steps = N = sim.n_steps
            self.n_control = K = -(-N // self.n_sub)
        self._N, self._K = N, K          # rows and control periods of one window
        self._i0 = self._k0 = 0          # physics steps and periods before the window
        self._xd, self._xdd, self._xddd, self._cutl = [], [], [], []
        self._window(0, 0)
        self._has_cut = (sc.disturbance.kind != "none") if self.unbounded else \
            bool(np.any(self.cut))
        der = self.plant.derived
        self.torque_limit = der.torque_limit if der.torque_limit is not None else math.inf
        # the A-axis range as a rigid end stop (plant.joint_limit), else unbounded
        self.range = self.plant.joint_range if sc.plant.joint_limit else (-math.inf, math.inf)
        self._ready = False
        self.done = True            # until reset()
        self.status, self.message = "ok", ""

    def _window(self, i0: int, k0: int) -> None:
        """The profiles of the window that starts after i0 physics steps (k0 periods)."""
        N, K = self._N, self._K
        self._i0, self._k0 = i0, k0
        self.t_rows = (i0 + np.arange(N + 1)) * self.dt
        self.t_control = (k0 + np.arange(K)) * self.dt_control
        # Python floats for the controller: arithmetic on numpy scalars is several times slower
        xd, xdd, xddd = self.task.setpoint((k0 + np.arange(K + 1)) * self.dt_control)
        # in place: the step loop holds these lists
        self._xd[:], self._xdd[:], self._xddd[:] = xd.tolist(), xdd.tolist(), xddd.tolist()
        self.cut = self.task.cutting_torque(self.t_rows)
        self._cutl[:] = self.cut.tolist()

    # -- the interface -------------------------------------------------------------------------
    def reset(self, x0=None) -> Observation:
        """Start again at t = 0 from ``x0`` = (θ rad, θ̇ rad/s), default the scenario's."""
        from controllers import Measurement
        self._Measurement = Measurement
        th0, w0 = (self.scenario.sim.x0 if x0 is None else x0)
        th0, w0 = float(th0), float(w0)
        plant = self.plant
        plant.model.opt.timestep = self.dt
        plant.reset(th0, w0)
        s = self.scenario.sensors
        self.encoder = Encoder(s.encoder_step_deg, s.velocity, self.dt_control)
        if self._i0 or self._k0:
            self._window(0, 0)
        N = self._N
        # Python lists: a store is ~35 ns against ~170 ns into a numpy array.
        self._TH = [0.0] * (N + 1)
        self._W = [0.0] * (N + 1)
        self._MODE = [0] * (N + 1)
        self._TAU: list[float] = []    # per control period: applied (saturated) torque
        self._THM: list[float] = []    # per control period: the encoder value it was based on
        self._TCMD: list[float] = []   # per control period: the command as given
        self._i = 0                    # physics steps done
        self._k = 0                    # control periods done
        self._i_last = 0               # first physics row of the last step
        self.status, self.message = "ok", ""
        d = plant.data
        der = plant.derived
        # everything the step loop reads, gathered once (no attribute look-ups per step)
        self._loop = (plant.model, d, d.qpos, d.qvel, d.ctrl, plant.qadr, plant.dof,
                      plant.i_motor, plant.i_cut, der.mgd, der.viscous, der.i_b,
                      self.torque_limit, plant.gear.mode, self._rest_mode, mujoco.mj_step,
                      plant.set_mode, *self.range, self._cutl, self._TH, self._W, self._MODE,
                      N, self.n_sub, self.dt, plant, d.warning.number,
                      bytes(d.warning.number.nbytes), self._TAU.append, self._THM.append,
                      math.inf if self.unbounded else N)
        self._th, self._w = d.qpos.item(plant.qadr), d.qvel.item(plant.dof)
        self._cth = cos(self._th)
        self._ready = True
        self.done = N <= 0
        return self._observe()

    def step(self, tau_m: float, tau_cut: float | None = None) -> Observation:
        """Hold the motor torque ``tau_m`` (Nm, saturated) for one control period.

        ``tau_cut`` (Nm), when given, is the cutting torque on the gear over this period in
        place of the scenario's (an input from outside, as the FMU's).

        Returns the observation at the next control instant. A non-finite command ends the
        run as diverged, as does a state leaving |θ| < THETA_MAX, |θ̇| < OMEGA_MAX.
        """
        if self.done:
            raise RuntimeError(f"the run is over ({self.status}): call reset()"
                               if self._ready else "Twin.step() before reset()")
        tau = float(tau_m)
        k = self._k
        self._TCMD.append(tau)
        if not isfinite(tau):
            self.status = "diverged"
            self.message = f"controller returned {tau} at t = {k * self.dt_control:.4f} s"
            self.done = True
            return self._last_obs
        (m, d, qpos, qvel, ctrlv, qa, va, im, icut, mgd, visc, ib, lim, rule, rest, mj_step,
         set_mode, lo, hi, cutl, TH, W, MODE, N, nsub, dt, plant, warned, calm, tau_append,
         thm_append, end) = self._loop
        if self._i >= N:      # an unbounded run's window is full and nobody took it: drop it
            self.flush()
        tau = lim if tau > lim else (-lim if tau < -lim else tau)
        tau_append(tau)
        thm_append(self._thm)
        i = self._i
        if tau_cut is not None:
            self._hold_cut(i, float(tau_cut))
        has_cut = self._has_cut      # may change: an outside cutting torque (tau_cut)
        self._i_last = i
        th, w, cth = self._th, self._w, self._cth
        ctrlv[im] = tau
        tb = ib * tau
        cur = plant.mode
        known = False      # the mode for (th, w) is known from the check after the last step
        c = 0.0
        for _ in range(nsub if N - i >= nsub else N - i):
            if has_cut:
                c = cutl[i]
                ctrlv[icut] = c
                known = False
            if not known:
                tlt = mgd * cth + c - visc * w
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
                # An event inside the step (θ̇ through zero, θ onto an end, or the mesh torque
                # through zero: the mesh changes between fwd and back) is redone exactly from
                # the saved state; otherwise the rule at the new state gives this mode again.
                if w1 * sigma <= 0.0 or not lo <= th1 <= hi or \
                        rule(w1, tb, mgd * cth1 + c - visc * w1)[0] != mode:
                    _step_with_events(plant, th, w, (self._i0 + i) * dt, dt, tb, c, rest,
                                      lo, hi)
                    th1, w1 = qpos.item(qa), qvel.item(va)
                    cth1 = cos(th1)
                    cur = plant.mode
                    known = False
                else:
                    known = True
                th, w, cth = th1, w1, cth1
            i += 1
        self._i, self._th, self._w, self._cth = i, th, w, cth
        self._k = k = k + 1
        if warned.tobytes() != calm or not (abs(w) < OMEGA_MAX and abs(th) < THETA_MAX):
            # MuJoCo discards a bad input or resets a bad state (and warns): what follows
            # would not be the plant's
            self.status = "diverged"
            t = (self._i0 + i) * dt
            self.message = self._mujoco_complaint(warned, t) if warned.tobytes() != calm else (
                f"state left the bounds at t = {t:.4f} s "
                f"(θ = {th:.4g} rad, θ̇ = {w:.4g} rad/s)")
            self.done = True
            self._last_obs = self._last_obs._replace(t=t, theta=th, theta_dot=w)
            return self._last_obs
        self.done = i >= end
        if self.done and k * nsub != N:
            return self._observe_at_end()
        return self._observe()

    def flush(self) -> None:
        """Drop the rows held so far (an unbounded run: whoever keeps them takes
        ``history()`` first, as runner.run's ``sink`` does); the current state becomes the
        first row of the next window. Memory stays bounded however long the run goes."""
        if not self.unbounded:
            raise RuntimeError("only an unbounded twin (sim.duration = inf) flushes its rows")
        self._window(self._i0 + self._i, self._k)
        self._i = self._i_last = 0
        self._TAU.clear()
        self._THM.clear()
        self._TCMD.clear()

    def load_torque(self, theta, theta_dot, cut=0.0):
        """τ_lt = m g d cos θ + τ_cut − b θ̇ (Nm): the torque on the gear (vectorised)."""
        der = self.plant.derived
        return der.mgd * np.cos(theta) + cut - der.viscous * theta_dot

    @property
    def window_periods(self) -> int:
        """Control periods one window holds (the whole run when the duration is finite)."""
        return self._K

    @property
    def time(self) -> float:
        """Simulated time of the current state (s)."""
        return (self._i0 + self._i) * self.dt

    @property
    def state(self) -> tuple[float, float, int]:
        """(θ rad, θ̇ rad/s, mode) now."""
        return self._th, self._w, self.plant.mode

    def rows(self) -> dict[str, np.ndarray]:
        """The physics-step rows of the last step (for logging): the state at the start of each
        physics step with the torque and mode applied on it."""
        a, b = self._i_last, self._i
        tau = self._TAU[-1] if self._TAU else 0.0
        return {"t": self.t_rows[a:b].copy(), "theta": np.array(self._TH[a:b]),
                "theta_dot": np.array(self._W[a:b]), "tau_m": np.full(b - a, tau),
                "mode": np.array(self._MODE[a:b], dtype=np.int8)}

    # -- internals -----------------------------------------------------------------------------
    def _observe(self) -> Observation:
        k, th, w = self._k, self._th, self._w
        thm, wm = self.encoder(th, w)
        self._thm = thm
        j = k - self._k0
        obs = Observation(k * self.dt_control,
                          self._Measurement(thm, wm, self._xd[j], self._xdd[j], self._xddd[j]),
                          th, w, self.plant.mode)
        self._last_obs = obs
        return obs

    @staticmethod
    def _mujoco_complaint(warned, t: float) -> str:
        names = [mujoco.mjtWarning(j).name for j in np.flatnonzero(warned)]
        said = f": {_MUJOCO_SAID[-1]}" if _MUJOCO_SAID else ""
        return f"MuJoCo warned ({', '.join(names)}) in the step ending at t = {t:.4f} s{said}"

    def _observe_at_end(self) -> Observation:
        """The last observation of a run whose duration ends inside a control period: at the
        end time, not at the control instant after it."""
        t = self.time
        th, w = self._th, self._w
        thm, wm = self.encoder(th, w)
        self._thm = thm
        xd, xdd, xddd = (float(a[0]) for a in self.task.setpoint(np.array([t])))
        self._last_obs = Observation(t, self._Measurement(thm, wm, xd, xdd, xddd), th, w,
                                     self.plant.mode)
        return self._last_obs

    def _hold_cut(self, i: int, c: float) -> None:
        """The cutting torque c (Nm) on the physics steps of the coming period (the last period
        also on the final row, for history)."""
        N = self._N                  # rows of the window (the whole run when bounded)
        j = i + self.n_sub if i + self.n_sub < N else N + 1
        self._cutl[i:j] = [c] * (j - i)      # the same list object the step loop holds
        self.cut[i:j] = c
        self._has_cut = True

    def _rest_mode(self, th: float, tb: float, tlt: float) -> tuple[int, int]:
        """The power-flow rule at rest, and the end stop: pushed against it, the axis stays."""
        mode, sigma = self.plant.gear.mode(0.0, tb, tlt)
        lo, hi = self.range
        if (sigma > 0 and th >= hi) or (sigma < 0 and th <= lo):
            return STUCK, 0
        return mode, sigma

    # -- the whole run -------------------------------------------------------------------------
    def history(self) -> dict[str, np.ndarray]:
        """Every physics row so far (t_0 … t_i): the arrays a Result is made of.

        The final row holds the current state with the last input repeated; its mode comes
        from its own state by the same rule as every step.
        """
        plant = self.plant
        gear, der = plant.gear, plant.derived
        n = self._i
        th, w = self._th, self._w
        TH = self._TH[:n + 1]
        W = self._W[:n + 1]
        TH[n], W[n] = th, w
        TH, W = np.asarray(TH), np.asarray(W)
        nsub = self.n_sub
        nk = len(self._TAU)
        TAU = np.repeat(np.asarray(self._TAU, dtype=float), nsub)[:n + 1] if nk else np.zeros(n + 1)
        THM = np.repeat(np.asarray(self._THM, dtype=float), nsub)[:n + 1] if nk else TH.copy()
        if len(TAU) < n + 1:  # the final row repeats the last input
            TAU = np.append(TAU, TAU[-1] if len(TAU) else 0.0)
            THM = np.append(THM, THM[-1] if len(THM) else TH[-1])
        if math.isfinite(th):
            THM[n] = self.encoder.quantize(th)
        else:
            THM[n] = th
        TLT = self.load_torque(TH, W, self.cut[:n + 1] if self._has_cut else 0.0)
        MODE = np.asarray(self._MODE[:n + 1], dtype=np.int8)
        tb_n = der.i_b * TAU[n]
        MODE[n] = (self._rest_mode(th, tb_n, TLT[n]) if w == 0.0 else gear.mode(w, tb_n, TLT[n]))[0]
        t = self.t_rows[:n + 1]
        ref, ref_dot, _ = self.task.setpoint(t)
        return {"t": t, "theta": TH, "theta_dot": W, "theta_ref": ref, "theta_ref_dot": ref_dot,
                "theta_meas": THM, "tau_m": TAU, "mode": MODE, "tau_load": TLT,
                "p_loss": gear.loss_power(MODE, W, der.i_b * TAU, TLT),
                "tau_cmd": np.asarray(self._TCMD)}


def _step_with_events(plant, th0, w0, t0, dt, tb, cut, rest, lo=-math.inf, hi=math.inf):
    """Redo one physics step from (th0, w0) in sub-steps that end at its events.

    Events: θ̇ reaching zero (a stop: θ̇ := 0, then the band rule), θ reaching an end of the
    range [lo, hi] (a rigid end stop: θ := the end, θ̇ := 0; pushed on, the axis stays), and
    the power-flow function φ = J_g τ_b − A τ_lt changing sign while moving (fwd <-> back).
    Each is located by regula falsi on the sub-step length (the functions are smooth and
    nearly linear over one step); when several fall in one sub-step the earliest is taken.
    ``rest(th, tb, tlt)`` is the twin's mode rule at rest (with the end stop).
    """
    m, d = plant.model, plant.data
    qpos, qvel, qa, va = d.qpos, d.qvel, plant.qadr, plant.dof
    gear = plant.gear
    der = plant.derived
    mgd, visc = der.mgd, der.viscous

    def tlt(th, w):       # τ_lt (scalar: load_torque's formula, on Python floats)
        return mgd * math.cos(th) + cut - visc * w

    def phi(th, w):
        return gear.power_flow(tb, tlt(th, w))

    def trial(h):
        qpos[qa], qvel[va], d.time = th, w, t
        m.opt.timestep = h
        mujoco.mj_step(m, d)
        return float(qpos[qa]), float(qvel[va])

    def root(f_of_h, f0, f1, h1):
        """Regula falsi (Illinois) for f(h) = 0 on (0, h1), f0, f1 of opposite signs."""
        lo_, flo, hi_, fhi = 0.0, f0, h1, f1
        h, side = h1 * f0 / (f0 - f1), 0
        for _ in range(30):
            fh = f_of_h(h)
            if fh == 0.0 or hi_ - lo_ <= 1e-15 * h1:
                break
            if (fh > 0.0) == (flo > 0.0):
                lo_, flo = h, fh
                if side == -1:
                    fhi *= 0.5
                side = -1
            else:
                hi_, fhi = h, fh
                if side == 1:
                    flo *= 0.5
                side = 1
            if abs(fh) <= 1e-14 * (abs(f0) + abs(f1)):
                break
            h = lo_ + (hi_ - lo_) * flo / (flo - fhi)
        return h

    th, w, t, left = th0, w0, t0, dt
    forced = None
    try:
        for _ in range(8):   # a step holds at most a few events
            if w == 0.0:
                mode, sigma = rest(th, tb, tlt(th, 0.0))
            else:
                sigma = 1.0 if w > 0.0 else -1.0
                mode = forced if forced is not None else \
                    gear.mode(w, tb, tlt(th, w))[0]
            forced = None
            plant.set_mode(mode)
            th1, w1 = trial(left)
            if mode == STUCK:
                qpos[qa], qvel[va] = th, 0.0
                return
            found = []   # (h, kind, limit) of each event inside the sub-step
            if w1 * sigma <= 0.0:
                found.append((root(lambda h: trial(h)[1], w, w1, left), "stop", None))
            for end, out in ((hi, 1.0), (lo, -1.0)):
                if (th1 - end) * out > 0.0:        # the sub-step ends beyond this end
                    if (th - end) * out >= 0.0:    # already there, moving out: stop now
                        found.append((0.0, "end", end))
                    else:
                        found.append((root(lambda h, e=end: trial(h)[0] - e, th - end,
                                           th1 - end, left), "end", end))
            if w1 * sigma > 0.0 and gear.mode(w1, tb, tlt(th1, w1))[0] != mode:
                found.append((root(lambda h: phi(*trial(h)), phi(th, w), phi(th1, w1), left),
                              "switch", None))
            if not found:
                return
            h, kind, end = min(found)
            th1, w1 = trial(h) if h > 0.0 else (th, w)
            if kind == "stop":
                w1 = 0.0
            elif kind == "end":
                th1, w1 = end, 0.0
            else:
                forced = BACK if mode == FWD else FWD
            qpos[qa], qvel[va] = th1, w1
            th, w, t, left = th1, w1, t + h, left - h
            if left <= 1e-12 * dt:
                qpos[qa], qvel[va], d.time = th, w, t
                return
        qpos[qa], qvel[va], d.time = th, w, t
    finally:
        m.opt.timestep = dt

