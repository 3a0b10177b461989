"""a-axis frf with a controller: the open loop of the scenario's controller, measured.

A drive's measuring function for its control loop, done on the twin: the scenario's own
controller (built by the runner from its ``[controller]`` section, with its sensors and control
period) closes the loop through :class:`twin.core.loop.ClosedLoop` about an operating point of
constant velocity in mesh mode ``fwd`` (a ramp reference x_d = θ_s + ω0·t, ẋ_d = ω0, the
motor lifting the load, centred on θ0 as the plant's experiment), and a periodic multisine d
(one value per control period, Schroeder phases, a line every 1/period Hz below the control
rate's Nyquist frequency) is added at the plant input: τ_k = u_k + d_k, u_k the controller's
output (:class:`Breaker`). Around the loop u = −L·τ, so

    L(e^{jωT}) = −S_du / S_dτ   (= −S_τu / S_ττ on a noise-free loop;  L = C·P)

on the control-period sequences (scipy.signal.csd, boxcar window over whole periods, the first
period dropped). Referred to the injection d, the estimate is not biased by the sensors' noise
(the encoder's quantisation enters u and τ alike, so −S_τu/S_ττ would lean towards −1). Each
signal's drift (the load torque m g d cos θ changing along the ramp, a start transient) is
removed first as a parabola fitted to its period-to-period changes, which a periodic component
does not have (:func:`drift_removed`). The coherence is the lesser of d→τ and d→u: how much of
each repeats with d. Every loop of the controller is broken at the motor torque at once
(``loop = "plant_input"``).

A controller that logs the signals ``w_ref`` and ``w_m`` (the drive's cascade: speed setpoint,
motor velocity) gives two more loops from the same run: with P_ω = S_d,w_m/S_dτ and
W = S_d,w_ref/S_dτ, L = C_PI·(P_ω − W), so the speed loop (position loop open) is
L_ω = C_PI·P_ω = L·P_ω/(P_ω − W), and the position loop broken at the speed setpoint with the
speed loop closed is L_x = (L − L_ω)/(1 + L_ω), NaN (not determined) from the first line on
where the difference L − L_ω is less than DIFFERENCE_MIN of |L| (above the position loop's
band). They are
derived from logged signals, not measured by an injection inside the controller
(``derived = true``).

Margins (:func:`margins`): gain crossovers where |L| passes 0 dB, phase crossovers where the
unwrapped phase passes −180° (mod 360°), both interpolated linearly in log f between lines
(the lines of coherence below COHERENCE_MIN left out); the phase margin is the smallest
180° + ∠L at a gain crossover, the gain margin the smallest −20 log|L| > 0 at a phase
crossover; None (with the reason in ``notes``) when there is no such crossing in the band.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from twin.core.wormgear import FWD, MODE_NAMES

CASCADE_SIGNALS = ("w_ref", "w_m")
COHERENCE_MIN = 0.9    # lines below it (d->tau or d->u) are left out of the margins
DIFFERENCE_MIN = 0.05  # the position loop's path L - L_w below this part of |L|: undetermined


class Breaker:
    """The measuring function around a controller: it gives the controller the ramp
    reference, adds the multisine ``d`` (one value per control period) to its output, and
    keeps what the controller returned (``u``) and its logged signals (``rows``)."""

    signals: tuple = ()
    units: tuple = ()

    def __init__(self, controller, x_start: float, w0: float, d: np.ndarray):
        self.controller, self.x_start, self.w0, self.d = controller, x_start, w0, d
        names = tuple(getattr(controller, "signals", ()) or ())
        self.signal_names = names
        self.u: list[float] = []
        self.rows: list[tuple] = []

    def reset(self) -> None:
        self.controller.reset()
        self.u, self.rows = [], []

    def internals(self) -> tuple:
        return ()

    def __call__(self, t: float, m) -> float:
        from twin.core.loop import as_torque
        m = m._replace(x_d=self.x_start + self.w0 * t, xd_dot=self.w0, xd_ddot=0.0)
        u = as_torque(self.controller(t, m))
        if self.signal_names:
            self.rows.append(tuple(self.controller.internals()))
        k = len(self.u)
        self.u.append(u)
        return u + float(self.d[min(k, len(self.d) - 1)])


def phase_deg(L: np.ndarray) -> np.ndarray:
    """The phase of L in degrees, unwrapped along the lines (NaN lines skipped), the first
    in (−360°, 0°]."""
    ph = np.full(len(L), np.nan)
    ok = np.isfinite(L)
    if ok.any():
        p = np.degrees(np.unwrap(np.angle(L[ok])))
        ph[ok] = p - 360.0 * math.ceil(p[0] / 360.0)
    return ph


def _crossing(x0: float, x1: float, level: float) -> float:
    return (level - x0) / (x1 - x0)


def margins(f: np.ndarray, L: np.ndarray, coherence: np.ndarray | None = None) -> dict:
    """Gain and phase margins of a measured open loop (lines ``f`` Hz, values ``L``); lines
    whose ``coherence`` is below COHERENCE_MIN, or whose L is NaN, are left out (the
    crossings interpolated between the lines kept)."""
    notes = []
    keep = np.isfinite(L)
    if coherence is not None:
        keep &= np.asarray(coherence) >= COHERENCE_MIN
    if not keep.all():
        notes.append(f"{int((~keep).sum())} of {len(f)} lines left out (coherence < "
                     f"{COHERENCE_MIN:g}, or not determined): "
                     + ", ".join(f"{x:g}" for x in f[~keep][:12])
                     + (" ..." if (~keep).sum() > 12 else "") + " Hz")
    f, L = f[keep], L[keep]
    if len(f) < 2:
        notes.append(f"fewer than 2 lines with coherence >= {COHERENCE_MIN:g}: no margins")
        return {"gain_crossovers": [], "phase_crossovers": [], "phase_margin_deg": None,
                "gain_crossover_hz": None, "gain_margin_db": None, "phase_crossover_hz": None,
                "notes": notes}
    lf = np.log(f)
    g = 20 * np.log10(np.abs(L))
    ph = phase_deg(L)
    gain_x, phase_x = [], []
    for j in range(len(f) - 1):
        if (g[j] > 0) != (g[j + 1] > 0):
            t = _crossing(g[j], g[j + 1], 0.0)
            p = ph[j] + t * (ph[j + 1] - ph[j])
            pm = (p + 180.0 + 180.0) % 360.0 - 180.0
            gain_x.append({"frequency_hz": float(math.exp(lf[j] + t * (lf[j + 1] - lf[j]))),
                           "phase_margin_deg": float(pm)})
        s0, s1 = ph[j] + 180.0, ph[j + 1] + 180.0
        lo, hi = min(s0, s1), max(s0, s1)
        level = 360.0 * math.ceil(lo / 360.0)
        if level <= hi and s0 != s1 and level != s1:
            t = _crossing(s0, s1, level)
            g_at = g[j] + t * (g[j + 1] - g[j])
            phase_x.append({"frequency_hz": float(math.exp(lf[j] + t * (lf[j + 1] - lf[j]))),
                            "gain_margin_db": float(-g_at)})
    out = {"gain_crossovers": gain_x, "phase_crossovers": phase_x,
           "phase_margin_deg": None, "gain_crossover_hz": None,
           "gain_margin_db": None, "phase_crossover_hz": None, "notes": notes}
    if gain_x:
        worst = min(gain_x, key=lambda c: c["phase_margin_deg"])
        out["phase_margin_deg"], out["gain_crossover_hz"] = (worst["phase_margin_deg"],
                                                              worst["frequency_hz"])
    else:
        out["notes"].append(f"no gain crossover (|L| = 0 dB) between {f[0]:g} and "
                            f"{f[-1]:g} Hz: no phase margin")
    upper = [c for c in phase_x if c["gain_margin_db"] > 0]
    if upper:
        worst = min(upper, key=lambda c: c["gain_margin_db"])
        out["gain_margin_db"], out["phase_crossover_hz"] = (worst["gain_margin_db"],
                                                             worst["frequency_hz"])
    else:
        out["notes"].append(f"no phase crossover (-180 deg) with |L| < 0 dB between "
                            f"{f[0]:g} and {f[-1]:g} Hz: no gain margin")
    return out


def loop_scenario(raw: dict, ex, x0: tuple[float, float]) -> dict:
    """The scenario the loop runs: the file's plant, controller, sensors and periods; the
    experiment's duration and start; no reference of its own (the Breaker gives the ramp)."""
    sc = copy.deepcopy(raw)
    sim = dict(sc.get("sim", {}))
    sim.update({"duration": ex.period * ex.periods, "x0": list(x0)})
    sc["sim"] = sim
    sc.pop("reference", None)
    sc.pop("expect", None)
    return sc


def drift_removed(y: np.ndarray, n: int) -> np.ndarray:
    """``y`` less its drift, a parabola c1·t + c2·t² found from the changes from one period
    (n samples) to the next, y(t + n) − y(t) = c1·n + c2·(2 t n + n²), fitted by a line: a
    component periodic in n cancels there, so it is left untouched, while the drift of the
    operating point (the load torque, m g d cos θ along the ramp, a start transient) would
    leak into the lowest lines."""
    if len(y) < 2 * n:
        return y
    t = np.arange(len(y) - n, dtype=float)
    beta, alpha = np.polyfit(t, y[n:] - y[:-n], 1)
    c2 = beta / (2 * n)
    c1 = (alpha - c2 * n * n) / n
    t = np.arange(len(y), dtype=float)
    return y - (c1 * t + c2 * t * t)


def _spectra(fs: float, n: int, idx: np.ndarray, x: np.ndarray, *ys: np.ndarray):
    """S_xx and S_xy of each y at the bins ``idx`` (boxcar over whole periods of n, each
    signal's drift removed)."""
    from scipy import signal
    kw = dict(fs=fs, window="boxcar", nperseg=n, noverlap=0, detrend=False)
    x, ys = drift_removed(x, n), [drift_removed(y, n) for y in ys]
    _, Sxx = signal.welch(x, **kw)
    return Sxx[idx], [signal.csd(x, y, **kw)[1][idx] for y in ys]


def _coherence(fs: float, n: int, idx: np.ndarray, x: np.ndarray, y: np.ndarray):
    from scipy import signal
    x, y = drift_removed(x, n), drift_removed(y, n)
    return signal.coherence(x, y, fs=fs, window="boxcar", nperseg=n, noverlap=0,
                            detrend=False)[1][idx]


def cascade_loops(fs, n, idx, d, Sdt, L, names, rows) -> dict:
    """The speed loop and the position loop of a cascade from its logged signals (module
    docstring); {} when the controller does not log them."""
    if not all(s in names for s in CASCADE_SIGNALS) or len(rows) == 0:
        return {}
    S = np.asarray(rows, dtype=float)
    w_ref, w_m = (S[:, names.index(s)] for s in CASCADE_SIGNALS[:2])
    # referred to d, as L: P_ω = S_d,w_m/S_dτ and W = S_d,w_ref/S_dτ (the position loop's
    # path into the speed setpoint); L = C_PI·(P_ω − W), so L_ω = C_PI·P_ω = L·P_ω/(P_ω − W)
    _, (Sdw, Sdr) = _spectra(fs, n, idx, d, w_m, w_ref)
    L_w = L * Sdw / (Sdw - Sdr)
    # L − L_ω, the position loop's path, is a difference of two estimates: from the first
    # line where it is a small part of L on (above the position loop's band) it is not
    # determined (NaN)
    path = L - L_w
    ok = np.cumprod(np.abs(path) >= DIFFERENCE_MIN * np.abs(L)).astype(bool)
    L_x = np.where(ok, path / (1.0 + L_w), np.nan)
    return {"speed": L_w, "position": L_x}


def measure_loop(raw: dict, ex, source: str | None = None) -> dict:
    """Run the scenario's controller about the operating point (|θ̇| = ``ex.speed`` through
    the scenario's θ0, mode fwd) with the multisine at the plant input; its open loops."""
    from twin.core.loop import ClosedLoop
    from twin.core.runner import prepare
    from twin.core.scenario import from_dict
    from twin.core.twin import Twin
    from twin.errors import ScenarioError
    from twin.studies.frf_excitation import multisine, operating_speed

    base = from_dict(copy.deepcopy(raw), source)
    dt = base.sim.dt_control
    n = int(round(ex.period / dt))
    if abs(n * dt - ex.period) > 1e-9 * ex.period or n < 8:
        raise ScenarioError("--period", f"{ex.period:g} s is not a whole number (>= 8) of "
                            f"control periods of {dt:g} s", source)
    f_top = 0.5 / dt if ex.f_max is None else min(ex.f_max, 0.5 / dt)
    k = np.arange(1, n // 2 + 1)
    k = k[(k / ex.period <= f_top) & (k < n / 2)]      # below the Nyquist frequency
    lines = k / ex.period
    d = np.tile(multisine(lines, ex.period, dt, ex.amplitude), ex.periods + 1)
    th0 = float(base.sim.x0[0])
    prep = prepare(from_dict(loop_scenario(raw, ex, (th0, 0.0)), source))
    w0 = operating_speed(prep.plant.derived, th0, ex.speed)
    # centred on θ0 as the plant's experiment (frf.measure)
    x_start = th0 - w0 * ex.period * (1 + ex.periods) / 2
    sc = from_dict(loop_scenario(raw, ex, (x_start, w0)), source)
    breaker = Breaker(prep.controller, x_start, w0, d)
    loop = ClosedLoop(Twin(sc, prep.plant), breaker)
    r = loop.run()
    if r.status != "ok":
        raise RuntimeError(f"the closed-loop experiment ended {r.status}: {r.message}")
    lim = loop.torque_limit
    tau = np.clip(np.asarray(r.tau_cmd, dtype=float), -lim, lim)
    K = n * ex.periods
    tau, u, d = tau[n:K], np.asarray(breaker.u, dtype=float)[n:K], d[n:K]
    fs = 1.0 / dt
    # referred to the injection d (uncorrelated with the sensors' noise, which enters u and
    # τ alike): −S_du/S_dτ, the same as −S_τu/S_ττ on a noise-free loop
    _, (Sdt, Sdu) = _spectra(fs, n, k, d, tau, u)
    L = -Sdu / Sdt
    nsub = sc.sim.n_sub
    modes = r.mode[n * nsub:K * nsub]
    loops = {"plant_input": L}
    loops.update(cascade_loops(fs, n, k, d, Sdt, L, breaker.signal_names,
                               breaker.rows[n:K]))
    # how much of τ and of u repeats with d from one period to the next
    coherence = np.minimum(_coherence(fs, n, k, d, tau), _coherence(fs, n, k, d, u))
    return {"f": lines, "loops": loops, "coherence": coherence,
            "controller": sc.controller.kind, "speed_rad_s": w0, "dt_control_s": dt,
            "mode": MODE_NAMES[FWD], "mode_fraction": float(np.mean(modes == FWD)),
            "saturated_fraction": float(np.mean(np.abs(tau) >= lim)),
            "lines": len(lines), "f_min_hz": float(lines[0]), "f_max_hz": float(lines[-1])}


LOOP_TEXT = {
    "plant_input": "every loop of the controller broken at the motor torque: "
                   "L = -S_d_u/S_d_tau with tau = u + d, d the multisine injected (measured)",
    "speed": "the speed loop, position loop open: L_w = C_PI P_w = L P_w/(P_w - W) from the "
             "logged w_m and w_ref (derived from the same run)",
    "position": "the position loop broken at the speed setpoint, speed loop closed: "
                "(L - L_w)/(1 + L_w) (derived from the same run; NaN from the first line on "
                f"where |L - L_w| < {DIFFERENCE_MIN:g} |L|)",
}


def summary(ol: dict) -> dict:
    """frf.json's ``open_loop``: which loops, their margins, the experiment."""
    loops = {}
    for name, L in ol["loops"].items():
        loops[name] = {"what": LOOP_TEXT[name], "derived": name != "plant_input",
                       **margins(ol["f"], L, ol["coherence"])}
    out = {"loop": "plant_input", "loops": loops}
    out.update({k: v for k, v in ol.items() if k not in ("f", "loops", "coherence")})
    if ol["saturated_fraction"] > 0:
        loops["plant_input"]["notes"].append(
            f"the torque limit held {100 * ol['saturated_fraction']:.1f} % of the periods: "
            "not the linear loop")
    return out


def csv_text(ol: dict) -> str:
    """open_loop.csv: a row per line, gain (dB) and phase (deg, unwrapped) of each loop and
    the coherence of tau and u."""
    names = list(ol["loops"])
    head = ["frequency_hz"] + [f"{n}_{q}" for n in names for q in ("gain_db", "phase_deg")]
    cols = [ol["f"]]
    for n in names:
        L = ol["loops"][n]
        cols += [20 * np.log10(np.abs(L)), phase_deg(L)]
    cols.append(ol["coherence"])
    rows = [",".join(head + ["coherence"])]
    rows += [",".join(repr(float(c[j])) for c in cols) for j in range(len(ol["f"]))]
    return "\n".join(rows) + "\n"


def draw(ol: dict, info: dict, gain_ax, phase_ax, nyquist_ax) -> None:
    """The open loops' Bode plot (crossovers marked) and the Nyquist plot of L near -1."""
    f = ol["f"]
    for name, L in ol["loops"].items():
        style = "-" if name == "plant_input" else "--"
        gain_ax.semilogx(f, 20 * np.log10(np.abs(L)), style, label=name)
        phase_ax.semilogx(f, phase_deg(L), style, label=name)
    m = info["loops"]["plant_input"]
    if m["gain_crossover_hz"] is not None:
        gain_ax.axvline(m["gain_crossover_hz"], color="grey", ls=":", lw=0.8)
        phase_ax.axvline(m["gain_crossover_hz"], color="grey", ls=":", lw=0.8)
    if m["phase_crossover_hz"] is not None:
        gain_ax.axvline(m["phase_crossover_hz"], color="grey", ls="-.", lw=0.8)
        phase_ax.axvline(m["phase_crossover_hz"], color="grey", ls="-.", lw=0.8)
    gain_ax.axhline(0.0, color="k", lw=0.6)
    gain_ax.set_ylabel("open loop gain, dB")
    gain_ax.set_title(f"{ol['controller']}: GM {_num(m['gain_margin_db'], 'dB')}, "
                      f"PM {_num(m['phase_margin_deg'], 'deg')} (plant input)")
    gain_ax.legend(fontsize=8)
    phase_ax.set_ylabel("phase, deg")
    phase_ax.set_xlabel("frequency, Hz")
    L = ol["loops"]["plant_input"]
    nyquist_ax.plot(L.real, L.imag, ".-", ms=2, lw=0.8, label="L, plant input")
    t = np.linspace(0, 2 * np.pi, 200)
    nyquist_ax.plot(np.cos(t), np.sin(t), color="grey", lw=0.6)
    nyquist_ax.plot([-1], [0], "r+", ms=10)
    nyquist_ax.set_xlim(-3, 1.5)
    nyquist_ax.set_ylim(-2.5, 2.5)
    nyquist_ax.set_aspect("equal")
    nyquist_ax.set_xlabel("Re L")
    nyquist_ax.set_ylabel("Im L")
    nyquist_ax.set_title("Nyquist (near -1)")
    for ax in (gain_ax, phase_ax, nyquist_ax):
        ax.grid(True, which="both", alpha=0.3)


def _num(x, unit: str) -> str:
    return "none in band" if x is None else f"{x:.1f} {unit}"


def report_line(info: dict, out) -> str:
    """The command's line for the open loops (``info`` = :func:`summary`)."""
    parts = []
    for name, m in info["loops"].items():
        gm = "none in band" if m["gain_margin_db"] is None else \
            f"{m['gain_margin_db']:.1f} dB at {m['phase_crossover_hz']:.1f} Hz"
        pm = "none in band" if m["phase_margin_deg"] is None else \
            f"{m['phase_margin_deg']:.1f} deg at {m['gain_crossover_hz']:.1f} Hz"
        if not m["gain_crossovers"] and not m["phase_crossovers"] and any(
                n.startswith("fewer than 2 lines") for n in m["notes"]):
            parts.append(f"{name}{' (derived)' if m['derived'] else ''}: not measured "
                         f"(coherence < {COHERENCE_MIN:g} on nearly every line: raise "
                         "--amplitude or --periods)")
            continue
        parts.append(f"{name}{' (derived)' if m['derived'] else ''}: gain margin {gm}, "
                     f"phase margin {pm}")
    sat = info["saturated_fraction"]
    tail = f"; torque limit held {100 * sat:.1f} % of periods" if sat > 0 else ""
    return (f"{out}: open loop of {info['controller']} ({100 * info['mode_fraction']:.1f} % "
            f"of rows in {info['mode']}): " + "; ".join(parts) + tail)
