"""The closed-loop runner: physics at dt_physics (MuJoCo, RK4), the controller at dt_control
with zero-order hold, torque saturation, the mesh modes and accurately located stops.

Per physics step the only Python work is the mode decision (a few float operations; the
gains are written into the model only when the mode changes) and storing the state into
preallocated arrays. When a step carries θ̇ through zero the step is split at the crossing
(secant on θ̇, from the saved state), θ̇ is set to 0, the band rule decides, and the rest of the
step runs in the new mode: a stop taken a step late would shift the whole trajectory.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from twin.errors import ScenarioError
from twin.plant import Plant
from twin.params import PlantParams
from twin.result import Result
from twin.scenario import Scenario, from_dict, load_scenario
from twin.sensors import Encoder
from twin.wormgear import BACK, FWD, STUCK

THETA_MAX = 1e3     # rad: beyond this (or non-finite) the run has diverged
OMEGA_MAX = 1e3     # rad/s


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


def as_scenario(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, dict):
        return from_dict(scenario)
    if isinstance(scenario, (str, Path)):
        return load_scenario(scenario)
    raise TypeError(f"expected a Scenario, a dict or a path, not {type(scenario).__name__}")


def prepare(scenario, controller=None) -> Prepared:
    """Build the plant and controller and check what needs them; ScenarioError on bad input."""
    sc = as_scenario(scenario)
    src = sc.source
    try:
        plant = Plant(sc.plant)
    except ValueError as e:
        raise ScenarioError("plant", str(e), src) from None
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
    return Prepared(sc, plant, controller, params or dict(sc.controller.params))


def simulate(scenario, controller=None, progress=None) -> Result:
    """Run one scenario (a Scenario, a parsed dict, or a path) and return its Result.

    ``controller``: an object following the controller protocol (controllers.Controller) to
    use instead of the scenario's ``[controller]``. ``progress(fraction)`` is called now and
    then with the simulated fraction done.
    """
    prep = scenario if isinstance(scenario, Prepared) else prepare(scenario, controller)
    return run(prep, progress)


def disturbance_profile(sc: Scenario, t: np.ndarray) -> np.ndarray:
    """The external cutting torque (Nm) at the physics steps' start times."""
    d = sc.disturbance
    if d.kind == "none":
        return np.zeros_like(t)
    if d.kind == "steps":
        out = np.zeros_like(t)
        for t0, v in d.torque:
            out[t >= t0 - 1e-12] = v
        return out
    on = t >= d.start - 1e-12
    if d.kind == "sine":
        return np.where(on, d.offset + d.amplitude * np.sin(d.omega * (t - d.start)), 0.0)
    rng = np.random.default_rng([sc.sim.seed, 0xC0FFEE])
    idx = np.floor((t - d.start) / d.hold + 1e-9).astype(int)
    draws = rng.normal(d.offset, d.std, size=max(int(idx.max()) + 1, 1)) if d.std > 0 else \
        np.full(max(int(idx.max()) + 1, 1), d.offset)
    return np.where(on, draws[np.clip(idx, 0, None)], 0.0)


def run(prep: Prepared, progress=None) -> Result:
    from controllers import Measurement

    sc, plant, ctrl = prep.scenario, prep.plant, prep.controller
    sim = sc.sim
    dt, dtc, nsub, N = sim.dt_physics, sim.dt_control, sim.n_sub, sim.n_steps
    K = -(-N // nsub)
    t_rows = np.arange(N + 1) * dt
    t_ctrl = np.arange(K) * dtc
    # Python floats for the controller: arithmetic on numpy scalars is several times slower
    xd, xdd, xddd = (a.tolist() for a in sc.reference(t_ctrl))
    cut = disturbance_profile(sc, t_rows)
    has_cut = bool(np.any(cut))
    cutl = cut.tolist()

    m, d = plant.model, plant.data
    m.opt.timestep = dt
    plant.reset(*sim.x0)
    ctrl.reset()
    enc = Encoder(sc.sensors.encoder_step_deg, sc.sensors.velocity, dtc)
    qpos, qvel, ctrlv = d.qpos, d.qvel, d.ctrl
    qa, va = plant.qadr, plant.dof
    im, icut = plant.i_motor, plant.i_cut
    gear = plant.gear
    A, Jg = gear.A, gear.J_g
    start_mode = gear.start_mode
    der = plant.derived
    mgd, visc, ib = der.mgd, der.viscous, der.i_b
    lim = der.torque_limit if der.torque_limit is not None else math.inf
    step, set_mode, cos = mujoco.mj_step, plant.set_mode, math.cos
    # the A-axis range as a rigid end stop (plant.joint_limit), else unbounded
    lo, hi = plant.joint_range if sc.plant.joint_limit else (-math.inf, math.inf)

    # Python lists: a store is ~35 ns against ~170 ns into a numpy array.
    TH = [0.0] * (N + 1); W = [0.0] * (N + 1); MODE = [0] * (N + 1)
    TAUK, THMK, TCMD, SIGK = [], [], [], []
    sig_names = tuple(getattr(ctrl, "signals", ()) or ())
    internals = getattr(ctrl, "internals", None) if sig_names else None

    status, message = "ok", ""
    th, w = qpos.item(qa), qvel.item(va)
    cth = cos(th)
    cur = plant.mode
    i = 0
    k_done = 0
    every = max(K // 20, 1)
    t_wall = time.perf_counter()
    for k in range(K):
        thm, wm = enc(th, w)
        tau = float(ctrl(k * dtc, Measurement(thm, wm, xd[k], xdd[k], xddd[k])))
        TCMD.append(tau)
        if internals is not None:
            SIGK.append(internals())
        if not math.isfinite(tau):
            status, message = "diverged", f"controller returned {tau} at t = {k * dtc:.4f} s"
            break
        tau = lim if tau > lim else (-lim if tau < -lim else tau)
        TAUK.append(tau)
        THMK.append(thm)
        ctrlv[im] = tau
        tb = ib * tau
        for _ in range(nsub if N - i >= nsub else N - i):
            c = cutl[i] if has_cut else 0.0
            tlt = mgd * cth + c - visc * w
            if w == 0.0:
                mode, sigma = start_mode(tb, tlt)
                if (sigma > 0 and th >= hi) or (sigma < 0 and th <= lo):
                    mode = STUCK        # pushed against the end stop
            else:
                sigma = 1.0 if w > 0.0 else -1.0
                mode = FWD if (Jg * tb - A * tlt) * w > 0.0 else BACK
            if mode != cur:
                set_mode(mode)
                cur = mode
            if has_cut:
                ctrlv[icut] = c
            TH[i] = th; W[i] = w; MODE[i] = mode
            step(m, d)
            if mode == STUCK:
                qpos[qa] = th       # exactly at rest (gravity of balanced parts cancels
                qvel[va] = 0.0      # only to rounding)
            else:
                th1, w1 = qpos.item(qa), qvel.item(va)
                cth1 = cos(th1)
                # An event inside the step (θ̇ through zero, or T_g through zero: the mesh
                # changes between fwd and back) is redone exactly from the saved state.
                if w1 * sigma <= 0.0 or not lo <= th1 <= hi or \
                        ((Jg * tb - A * (mgd * cth1 + c - visc * w1)) * w1 > 0.0) != (mode == FWD):
                    _step_with_events(plant, th, w, i * dt, dt, tb, c, lo, hi)
                    th1, w1 = qpos.item(qa), qvel.item(va)
                    cth1 = cos(th1)
                    cur = plant.mode
                th, w, cth = th1, w1, cth1
            i += 1
        k_done = k + 1
        if not (abs(w) < OMEGA_MAX and abs(th) < THETA_MAX):
            status = "diverged"
            message = f"state left the bounds at t = {i * dt:.4f} s (θ = {th:.4g} rad, θ̇ = {w:.4g} rad/s)"
            break
        if progress is not None and k % every == 0:
            progress(k / K)
    wall = time.perf_counter() - t_wall
    if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0 and status == "ok":
        status, message = "diverged", "MuJoCo reported a bad acceleration (state reset)"

    # Final row: the state at t_N (or where the run stopped), the last input repeated.
    n = i
    TH[n], W[n] = th, w
    TH = np.asarray(TH[:n + 1]); W = np.asarray(W[:n + 1])
    nk = len(TAUK)
    TAU = np.repeat(np.asarray(TAUK, dtype=float), nsub)[:n + 1] if nk else np.zeros(n + 1)
    THM = np.repeat(np.asarray(THMK, dtype=float), nsub)[:n + 1] if nk else TH.copy()
    if len(TAU) < n + 1:  # the final row repeats the last input
        TAU = np.append(TAU, TAU[-1] if len(TAU) else 0.0)
        THM = np.append(THM, THM[-1] if len(THM) else TH[-1])
    THM[n] = enc.quantize(th)
    TLT = mgd * np.cos(TH) + (cut[:n + 1] if has_cut else 0.0) - visc * W
    MODE = np.asarray(MODE[:n + 1], dtype=np.int8)
    # the final row's mode from its own state, by the same rule as the loop
    if w == 0.0:
        MODE[n], sigma = start_mode(ib * TAU[n], TLT[n])
        if (sigma > 0 and th >= hi) or (sigma < 0 and th <= lo):
            MODE[n] = STUCK
    else:
        MODE[n] = FWD if (Jg * ib * TAU[n] - A * TLT[n]) * w > 0.0 else BACK
    t = t_rows[:n + 1]
    ref, ref_dot, _ = sc.reference(t)
    p_loss = gear.loss_power(MODE, W, ib * TAU, TLT)
    SIG = np.asarray(SIGK, dtype=float).reshape(len(SIGK), len(sig_names))
    sig_units = tuple(getattr(ctrl, "units", ()) or ())
    signals = {name: SIG[:, j] for j, name in enumerate(sig_names)}
    if progress is not None:
        progress(1.0)
    return Result(
        scenario=sc, t=t, theta=TH, theta_dot=W, theta_ref=ref,
        theta_ref_dot=ref_dot, theta_meas=THM, tau_m=TAU, mode=MODE,
        tau_load=TLT, p_loss=p_loss, t_control=t_ctrl[:len(SIGK) or k_done], signals=signals,
        signal_units=dict(zip(sig_names, sig_units)), tau_cmd=np.asarray(TCMD), status=status,
        message=message, wall_time_s=wall, derived=der.as_dict(), plant=plant,
        controller_params=prep.controller_params)


def _step_with_events(plant, th0, w0, t0, dt, tb, cut, lo=-math.inf, hi=math.inf):
    """Redo one physics step from (th0, w0) in sub-steps that end at its events.

    Events: θ̇ reaching zero (a stop: θ̇ := 0, then the band rule), θ reaching an end of the
    range [lo, hi] (a rigid end stop: θ := the end, θ̇ := 0; pushed on, the axis stays), and
    the power-flow function φ = J_g τ_b − A τ_lt changing sign while moving (fwd <-> back).
    Each is located by regula falsi on the sub-step length (the functions are smooth and
    nearly linear over one step); when several fall in one sub-step the earliest is taken.
    """
    m, d = plant.model, plant.data
    qpos, qvel, qa, va = d.qpos, d.qvel, plant.qadr, plant.dof
    gear = plant.gear
    A, Jg = gear.A, gear.J_g
    der = plant.derived
    mgd, visc = der.mgd, der.viscous

    def phi(th, w):
        return Jg * tb - A * (mgd * math.cos(th) + cut - visc * w)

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
                mode, sigma = gear.start_mode(tb, mgd * math.cos(th) + cut)
                if (sigma > 0 and th >= hi) or (sigma < 0 and th <= lo):
                    mode = STUCK
            else:
                sigma = 1.0 if w > 0.0 else -1.0
                mode = forced if forced is not None else \
                    (FWD if phi(th, w) * w > 0.0 else BACK)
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
            if (phi(th1, w1) * w1 > 0.0) != (mode == FWD) and w1 * sigma > 0.0:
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
