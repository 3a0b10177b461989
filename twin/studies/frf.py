"""a-axis frf: the plant's frequency response from motor torque to motor velocity.

A drive's measuring function, done on the twin: about an operating point of constant velocity
in mesh mode ``fwd`` (the motor lifts the load: θ̇ against the load torque's sign), a periodic
multisine torque (Schroeder phases, one line per 1/period Hz) is added to the torque that
holds the operating point: the load's torque by eq. 1 in ``fwd`` plus a motor-speed P loop of
HOLD_HZ bandwidth (below the band measured) that keeps the mean speed; the analysed periods
are centred on the scenario's θ0 (the load torque drifts least there when θ0 = 0). The twin
runs it with the torque held one physics step (the control period is set to dt_physics) and
the true motor velocity (φ̇_m on a compliant plant, i_b·i_wg·θ̇ on a rigid one) is the
output. The estimate is S_uy/S_uu (scipy.signal.csd/welch, boxcar window over whole periods,
the first period dropped as the transient), with the coherence, at the excited lines only.

Outputs in DIR: ``frf.csv`` (frequency_hz, gain_db, phase_deg, coherence), ``frf.json``
(resonance_hz, antiresonance_hz, mode, the operating point, the fraction of rows in that mode,
and with a belt the two-mass formula's values) and ``frf.png`` (Bode plot, the formula beside
it). The gain is in dB of (rad/s)/Nm.

With a controller in the scenario (``[controller]`` of a kind other than ``open_loop``) and
without ``--plant-only``, the open loop of that controller is measured too
(twin/studies/frf_loop.py): ``open_loop.csv``, frf.json's ``open_loop`` (margins, crossovers,
which loop) and its Bode and Nyquist panels beside the plant's in frf.png.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from twin.core.wormgear import FWD, MODE_NAMES
from twin.studies.frf_excitation import Experiment, multisine, operating_speed

__all__ = ["Experiment", "multisine", "operating_speed", "measure", "write", "main"]

HOLD_HZ = 2.0          # Hz, bandwidth of the operating point's speed loop on the rigid drive
F_MIN_HZ = 2.0         # the lowest line excited (below it the speed loop acts)


class _Holder:
    """The operating point's torque plus the multisine: a controller for the twin's loop."""

    signals: tuple = ()
    units: tuple = ()

    def __init__(self, der, ratio: float, w0: float, excitation: np.ndarray, dt: float):
        self.der, self.ratio, self.w0, self.u, self.dt = der, ratio, w0, excitation, dt
        # the speed loop's gain: HOLD_HZ on the whole drive reflected to the motor shaft, so
        # that its transient (the multisine's mean velocity) has settled within the first
        # period, which is dropped
        self.gain = 2 * math.pi * HOLD_HZ / (der.g1 * der.i_b * ratio)

    def reset(self) -> None:
        pass

    def internals(self) -> tuple:
        return ()

    def __call__(self, t: float, m) -> float:
        d = self.der
        # eq. 1 at constant speed in fwd: τ_b = −C1 τ_lt
        tau_lt = d.mgd * math.cos(m.theta) - d.viscous * self.w0
        hold = -d.C1 * tau_lt / d.i_b
        wm = m.motor_velocity if m.motor_velocity is not None else self.ratio * m.theta_dot
        k = min(int(round(t / self.dt)), len(self.u) - 1)
        return hold + self.gain * (self.ratio * self.w0 - wm) + float(self.u[k])


def two_mass_response(f: np.ndarray, J_1: float, J_2: float, k: float, c: float) -> np.ndarray:
    """Motor velocity / motor torque of the two-mass drive, (rad/s)/Nm:
    (J_2 s² + c s + k) / (s (J_1 J_2 s² + c (J_1 + J_2) s + k (J_1 + J_2)))."""
    s = 2j * math.pi * f
    return (J_2 * s ** 2 + c * s + k) / (s * (J_1 * J_2 * s ** 2 + c * (J_1 + J_2) * s
                                              + k * (J_1 + J_2)))


def _extremum(f: np.ndarray, y: np.ndarray, j: int) -> float:
    """The extremum near line j by a parabola through log-gains at j−1, j, j+1 (Hz)."""
    if j <= 0 or j >= len(f) - 1:
        return float(f[j])
    a, b, c = y[j - 1], y[j], y[j + 1]
    den = a - 2 * b + c
    off = 0.5 * (a - c) / den if den != 0 else 0.0
    return float(f[j] + max(-1.0, min(1.0, off)) * (f[j + 1] - f[j]))


def resonances(f: np.ndarray, G: np.ndarray) -> tuple[float | None, float | None]:
    """(resonance, antiresonance) in Hz from a measured response: the maximum and the minimum
    of |G|·f (the rigid drive's integrator taken out), the antiresonance below the resonance;
    None when the flattened gain varies less than 6 dB (a rigid drive)."""
    y = np.log(np.abs(G) * f)
    if y.max() - y.min() < math.log(2.0):
        return None, None
    jr = int(np.argmax(y))
    r = _extremum(f, y, jr)
    if jr == 0:
        return r, None
    ja = int(np.argmin(y[:jr]))
    return r, _extremum(f, -y, ja)


def experiment_scenario(raw: dict, ex: Experiment, dt: float) -> dict:
    """The scenario the twin runs: the file's plant, the experiment's sim, ideal sensors."""
    sc = copy.deepcopy(raw)
    th0 = float(sc.get("sim", {}).get("x0", [0.0, 0.0])[0])
    sim = dict(sc.get("sim", {}))
    sim.update({"dt_physics": dt, "dt_control": dt, "duration": ex.period * ex.periods,
                "x0": [th0, 0.0]})      # x0 is set to the operating point by measure()
    sc.update({"sim": sim, "sensors": {"encoder_step_deg": 0.0, "velocity": "ideal"},
               "controller": {"kind": "open_loop", "torque": [[0.0, 0.0]]}})
    sc.pop("reference", None)
    sc.pop("expect", None)
    return sc


def measure(raw: dict, ex: Experiment, source: str | None = None) -> dict:
    """Run the experiment of ``raw`` (a scenario dict) and estimate the response."""
    from scipy import signal

    from twin.core.runner import prepare
    from twin.core.scenario import from_dict
    from twin.errors import ScenarioError

    base = from_dict(copy.deepcopy(raw), source)
    dt = base.sim.dt_physics
    sc = experiment_scenario(raw, ex, dt)
    prep = prepare(from_dict(sc, source))
    plant, der = prep.plant, prep.plant.derived
    ratio = der.i_b * der.i_wg
    th0 = prep.scenario.sim.x0[0]
    w0 = operating_speed(der, th0, ex.speed)
    belt = plant.belt.values if plant.belt is not None else None
    fr_formula = None
    if belt is not None:
        fr_formula = belt.frequencies(der.C1, der.J_g, der.i_b)
    f_max = ex.f_max or (min(3.0 * fr_formula[0], 0.25 / dt) if fr_formula else
                         min(500.0, 0.25 / dt))
    if not f_max < 0.5 / dt:
        raise ScenarioError("--fmax", f"{f_max:g} Hz is not below the Nyquist frequency "
                            f"{0.5 / dt:g} Hz of dt_physics = {dt:g} s", source)
    df = 1.0 / ex.period
    lines = np.arange(math.ceil(F_MIN_HZ / df), math.floor(f_max / df) + 1) * df
    if len(lines) < 3:
        raise ScenarioError("--fmax", f"fewer than 3 lines between {F_MIN_HZ:g} and "
                            f"{f_max:g} Hz at a period of {ex.period:g} s", source)
    one = multisine(lines, ex.period, dt, ex.amplitude)
    u_ex = np.tile(one, ex.periods + 1)
    from twin.core.loop import ClosedLoop
    from twin.core.twin import Twin
    holder = _Holder(der, ratio, w0, u_ex, dt)
    # centred on θ0: the analysed periods pass θ0 half way, where the load torque (∝ cos θ
    # near θ0 = 0) drifts least; a drift of the operating point leaks into the lowest lines
    sc["sim"]["x0"] = [th0 - w0 * ex.period * (1 + ex.periods) / 2, w0]
    run_sc = from_dict(sc, source)
    r = ClosedLoop(Twin(run_sc, plant), holder).run()
    if r.status != "ok":
        raise RuntimeError(f"the experiment ended {r.status}: {r.message}")
    y_all = r.motor_velocity if r.motor_velocity is not None else ratio * r.theta_dot
    n = len(one)
    u, y, modes = r.tau_m[n:n * ex.periods], y_all[n:n * ex.periods], r.mode[n:n * ex.periods]
    fs = 1.0 / dt
    f, Puu = signal.welch(u, fs=fs, window="boxcar", nperseg=n, noverlap=0, detrend=False)
    _, Puy = signal.csd(u, y, fs=fs, window="boxcar", nperseg=n, noverlap=0, detrend=False)
    _, coh = signal.coherence(u, y, fs=fs, window="boxcar", nperseg=n, noverlap=0,
                              detrend=False)
    idx = np.rint(lines / (fs / n)).astype(int)
    G = Puy[idx] / Puu[idx]
    res, anti = resonances(lines, G)
    out = {"f": lines, "G": G, "coherence": coh[idx], "resonance_hz": res,
           "antiresonance_hz": anti, "mode": MODE_NAMES[FWD],
           "mode_fraction": float(np.mean(modes == FWD)), "speed_rad_s": w0,
           "theta0_rad": th0, "dt_physics_s": dt, "lines": len(lines),
           "f_min_hz": float(lines[0]), "f_max_hz": float(lines[-1]),
           "amplitude_rms_nm": ex.amplitude, "period_s": ex.period,
           "periods_analysed": ex.periods - 1, "belt": None}
    if belt is not None:
        J_2 = belt.J_2(der.C1, der.J_g, der.i_b)
        out["belt"] = {"stiffness_nm_rad": belt.k, "damping_nm_s_rad": belt.c,
                       "J_1": belt.J_1, "J_2": J_2, "resonance_formula_hz": fr_formula[0],
                       "antiresonance_formula_hz": fr_formula[1]}
        out["formula"] = two_mass_response(lines, belt.J_1, J_2, belt.k, belt.c)
    return out


def bode_figure(m: dict, title: str, ol: dict | None = None, ol_info: dict | None = None):
    """The plant's Bode plot; with an open loop measured (``ol``, its summary ``ol_info``)
    beside it the open loops' Bode plot and the Nyquist plot (twin/studies/frf_loop.py)."""
    import matplotlib.pyplot as plt
    f, G = m["f"], m["G"]
    if ol is None:
        fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    else:
        from twin.studies.frf_loop import draw
        fig = plt.figure(figsize=(18, 6.5))
        grid = fig.add_gridspec(2, 3)
        a1 = fig.add_subplot(grid[0, 0])
        a2 = fig.add_subplot(grid[1, 0], sharex=a1)
        b1 = fig.add_subplot(grid[0, 1])
        draw(ol, ol_info, b1, fig.add_subplot(grid[1, 1], sharex=b1),
             fig.add_subplot(grid[:, 2]))
    a1.semilogx(f, 20 * np.log10(np.abs(G)), label="twin (estimate)")
    a2.semilogx(f, np.degrees(np.angle(G)), label="twin (estimate)")
    if "formula" in m:
        F = m["formula"]
        a1.semilogx(f, 20 * np.log10(np.abs(F)), "--", label="two-mass formula")
        a2.semilogx(f, np.degrees(np.angle(F)), "--", label="two-mass formula")
    for key, style in (("resonance_hz", ":"), ("antiresonance_hz", "-.")):
        if m[key] is not None:
            for ax in (a1, a2):
                ax.axvline(m[key], color="grey", ls=style, lw=0.8)
    a1.set_ylabel("gain, dB of (rad/s)/Nm")
    a2.set_ylabel("phase, deg")
    a2.set_xlabel("frequency, Hz")
    a1.set_title(title)
    a1.legend()
    for ax in (a1, a2):
        ax.grid(True, which="both", alpha=0.3)
    if ol is not None:
        fig.tight_layout()
    return fig


OUTPUTS = ("frf.csv", "frf.json", "frf.png", "open_loop.csv")


def write(m: dict, out, name: str, ol: dict | None = None) -> dict:
    """frf.csv, frf.json and frf.png in ``out``; with the controller's open loop ``ol``
    (frf_loop.measure_loop) also open_loop.csv, frf.json's ``open_loop`` and its panels in
    frf.png. One set (twin.outputs.output_set): replaced whole, so a plant-only run leaves no
    open_loop.csv of an earlier one."""
    from twin.outputs.figures import png
    from twin.outputs.files import json_text
    from twin.outputs.output_set import OutputSet
    rows = ["frequency_hz,gain_db,phase_deg,coherence"]
    for f, g, c in zip(m["f"], m["G"], m["coherence"]):
        rows.append(f"{float(f)!r},{20 * math.log10(abs(g))!r},{math.degrees(np.angle(g))!r},"
                    f"{float(c)!r}")
    summary = {k: v for k, v in m.items() if k not in ("f", "G", "coherence", "formula")}
    title = (f"{name}: motor torque -> motor velocity, mode {m['mode']} at "
             f"{m['speed_rad_s']:+.3g} rad/s")
    with OutputSet(out, OUTPUTS) as outputs:
        outputs.write("frf.csv", "\n".join(rows) + "\n")
        info = None
        if ol is not None:
            from twin.studies import frf_loop
            info = summary["open_loop"] = frf_loop.summary(ol)
            outputs.write("open_loop.csv", frf_loop.csv_text(ol))
        outputs.write("frf.json", json_text(summary))
        outputs.write("frf.png", png(bode_figure(m, title, ol, info)))
        return outputs.commit()


def main(args) -> int:
    """The ``a-axis frf`` command (twin/cli.py parses the arguments)."""
    from pathlib import Path

    from twin.core.scenario import apply_override, parse_value, read_toml
    from twin.errors import ScenarioError
    from twin.outputs.files import check_writable
    from twin.outputs.report import EXIT_DIVERGED, EXIT_OK, cannot_write

    src = str(args.scenario)
    raw = read_toml(args.scenario)
    for item in args.set or ():
        k, eq, v = item.partition("=")
        if not eq or not k.strip():
            raise ScenarioError("--set", f"expected SECTION.KEY=VALUE, got {item!r}", src)
        apply_override(raw, k.strip(), parse_value(v.strip()))
    for name, v, ok, why in (("--speed", args.speed, args.speed > 0, "> 0 rad/s"),
                             ("--amplitude", args.amplitude, args.amplitude > 0, "> 0 Nm"),
                             ("--period", args.period, args.period > 0, "> 0 s"),
                             ("--periods", args.periods, args.periods >= 2, ">= 2")):
        if not (math.isfinite(v) and ok):
            raise ScenarioError(name, f"must be finite and {why}, got {v!r}", src)
    if args.fmax is not None and not (math.isfinite(args.fmax) and args.fmax > F_MIN_HZ):
        raise ScenarioError("--fmax", f"must be a frequency above {F_MIN_HZ:g} Hz, got "
                            f"{args.fmax!r}", src)
    _check_period(raw, args, src)
    out = Path(args.out)
    check_writable(out / "frf.json", "--out", src)
    ex = Experiment(args.speed, args.amplitude, args.period, args.periods, args.fmax)
    try:
        m = measure(raw, ex, src)
        ol = None if args.plant_only else measure_open_loop(raw, ex, src)
    except RuntimeError as e:
        import sys
        print(f"error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    try:
        write(m, out, raw.get("name", Path(src).stem), ol)
    except OSError as e:
        return cannot_write(e, out)
    b = m["belt"]
    fr = f"{m['resonance_hz']:.1f} Hz" if m["resonance_hz"] is not None else "none"
    fa = f"{m['antiresonance_hz']:.1f} Hz" if m["antiresonance_hz"] is not None else "none"
    line = (f"{out}: mode {m['mode']} ({100 * m['mode_fraction']:.1f} % of rows) at "
            f"{m['speed_rad_s']:+.3g} rad/s; resonance {fr}, antiresonance {fa}")
    if b is not None:
        line += (f" (two-mass formula {b['resonance_formula_hz']:.1f} / "
                 f"{b['antiresonance_formula_hz']:.1f} Hz)")
    print(line)
    if ol is not None:
        from twin.studies.frf_loop import report_line, summary
        print(report_line(summary(ol), out))
    return EXIT_OK


def measure_open_loop(raw: dict, ex: Experiment, source: str) -> dict | None:
    """The open loop of the scenario's controller (twin/studies/frf_loop.py); None when the
    scenario has none (``[controller] kind = "open_loop"``, the default)."""
    from twin.core.scenario import from_dict
    from twin.studies.frf_loop import measure_loop
    if from_dict(copy.deepcopy(raw), source).controller.kind == "open_loop":
        return None
    return measure_loop(raw, ex, source)


def _check_period(raw: dict, args, src: str) -> None:
    """--period a whole number of the scenario's physics steps, and of its control periods
    when its controller's open loop is measured too (bad input before anything runs)."""
    from twin.core.scenario import from_dict
    from twin.errors import ScenarioError
    sim = from_dict(copy.deepcopy(raw), src).sim
    steps = [("sim.dt_physics", sim.dt_physics)]
    if not args.plant_only and raw.get("controller", {}).get("kind", "open_loop") != "open_loop":
        steps.append(("sim.dt_control", sim.dt_control))
    for name, dt in steps:
        n = args.period / dt
        if round(n) < 1 or abs(n - round(n)) > 1e-9 * n:
            raise ScenarioError("--period", f"{args.period:g} s is not a whole number of "
                                f"{name} = {dt:g} s", src)
