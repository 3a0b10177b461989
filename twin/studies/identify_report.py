"""The outputs of ``a-axis identify``: identify.json, plant.toml, fit.png and report.md, each
written atomically (twin.outputs.files)."""

from __future__ import annotations

import math
from pathlib import Path

from twin.studies.identify import FITTABLE, IDENTIFIABLE_REL, Identification
from twin.outputs.files import json_text
from twin.outputs.output_set import OutputSet
from twin.core.scenario import to_toml

OUTPUTS = ("identify.json", "plant.toml", "fit.png", "report.md")


def plant_toml(ident: Identification) -> str:
    lines = [f"# a-axis identify {ident.log.source}: paste into a scenario (--base overrides "
             "kept, identifiable values fitted)"]
    for n in ident.names:
        if not ident.identifiable[n]:
            lines.append(f"# {n} not identifiable from this log: left at "
                         f"{_g(ident.base[n])} {FITTABLE[n].unit}")
    return "\n".join(lines) + "\n" + to_toml({"plant": ident.plant_table()}).lstrip("\n")


def _grid_kind(grid) -> str:
    if grid.uniform:
        return "the log's own period"
    if grid.on_grid:
        return "non-uniform log on a common grid: every row a control instant"
    return ("jittered log: each grid period holds the torque of the last row before it, θ "
            "compared at the log's times by Hermite interpolation")


def _g(v: float) -> str:
    return f"{v:.6g}"


def report_md(ident: Identification) -> str:
    j = ident.as_json()
    out = [f"# Identification of {ident.log.source}", "",
           f"{ident.n_samples} samples over {ident.log.t[-1]:.4g} s, replayed on the twin at "
           f"dt_control = {ident.grid.dt:.6g} s "
           f"({_grid_kind(ident.grid)}), "
           f"in {len(ident.windows)} windows ({sum(w.rest for w in ident.windows)} starting at "
           "rest).", "",
           "| parameter | value | 95 % interval | identifiable | started from |",
           "|---|---|---|---|---|"]
    for n in ident.names:
        p, u = j["params"][n], FITTABLE[n].unit
        if p["identifiable"]:
            lo, hi = p["ci95"]
            out.append(f"| {n} | {_g(p['value'])} {u} | [{_g(lo)}, {_g(hi)}] {u} | yes | "
                       f"{_g(p['base_value'])} {u} |")
        else:
            out.append(f"| {n} | — | — | **no** | {_g(p['base_value'])} {u} (kept) |")
    out += ["",
            f"- rms residual {ident.rms_residual_rad:.3g} rad against a noise level of "
            f"{ident.noise_rad:.3g} rad estimated from the log (4th differences)",
            f"- {ident.nfev} residual and {ident.njev} Jacobian evaluations, "
            f"{ident.wall_s:.2f} s; optimizer: {ident.status}",
            f"- identifiable: the 95 % half-width is below {IDENTIFIABLE_REL:.0%} of "
            "max(|value|, typical size); otherwise the log does not excite the parameter and "
            "it is left at its base value in plant.toml",
            "- the intervals are a sandwich covariance (per-window HAC, and the encoder's "
            "quantisation model on a quantised log: docs/identify.md); they assume the twin's "
            "model structure: a model error (unmodelled friction, a torque offset) biases the "
            "values whatever the interval",
            *[f"- **note**: {n}" for n in notes(ident)],
            "", "![fit](fit.png)", ""]
    return "\n".join(out)


def fit_figure(ident: Identification):
    from twin.outputs.figures import plt
    log = ident.log
    fig, ax = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    ax[0].plot(log.t, log.theta, color="0.55", lw=2.2, label="measured θ")
    ax[0].plot(log.t, ident.theta_fit, color="C0", lw=0.9, label="twin, fitted")
    ax[0].set_ylabel("θ (rad)")
    ax[0].legend(loc="best", fontsize=8)
    res = (ident.theta_fit - log.theta) * 1e3
    ax[1].plot(log.t, res, color="C3", lw=0.6)
    ax[1].set_ylabel("residual (mrad)")
    ax[1].set_title(f"rms {ident.rms_residual_rad:.3g} rad, noise {ident.noise_rad:.3g} rad",
                    fontsize=9)
    ax[2].step(log.t, log.tau_m, where="post", color="C2", lw=0.8)
    ax[2].set_ylabel("τ_m (Nm)")
    ax[2].set_xlabel("t (s, from the log's first row)")
    for w in ident.windows:
        for a in ax:
            a.axvline(w.g0 * ident.grid.dt, color="0.85", lw=0.6, zorder=0)
    fig.suptitle("a-axis identify: measured and fitted θ (window starts in grey)", fontsize=10)
    return fig


def write_outputs(ident: Identification, out_dir: str | Path) -> dict[str, Path]:
    """The four outputs, replacing the folder's set whole (twin.outputs.output_set)."""
    from twin.outputs.figures import png
    with OutputSet(out_dir, OUTPUTS) as outputs:
        outputs.write("identify.json", json_text(ident.as_json()))
        outputs.write("plant.toml", plant_toml(ident))
        outputs.write("fit.png", png(fit_figure(ident)))
        outputs.write("report.md", report_md(ident))
        return outputs.commit()


def summary_lines(ident: Identification) -> list[str]:
    """What the command line prints."""
    lines = []
    for n in ident.names:
        u = FITTABLE[n].unit
        if ident.identifiable[n]:
            v = ident.value[n]
            lo, hi = ident.ci95[n]
            rel = (hi - lo) / 2 / abs(v) if v else math.inf
            lines.append(f"  {n:10s} {_g(v):>10s} {u:9s} 95 % [{_g(lo)}, {_g(hi)}] "
                         f"(±{rel:.2%})")
        else:
            lines.append(f"  {n:10s} {'—':>10s} {u:9s} not identifiable from this log "
                         f"(kept {_g(ident.base[n])})")
    lines.append(f"  rms residual {ident.rms_residual_rad:.3g} rad (noise "
                 f"{ident.noise_rad:.3g} rad), {ident.n_samples} samples, "
                 f"{len(ident.windows)} windows, {ident.wall_s:.2f} s")
    if ident.rms_motor_rad is not None:     # behind a belt: θ's residual says little of k
        lines.append(f"  motor angle rms residual {ident.rms_motor_rad:.3g} rad")
    lines += [f"  note: {n}" for n in notes(ident)]
    return lines


def notes(ident: Identification) -> list[str]:
    """The warnings the report and the command line add: the misfit, the belt fit's."""
    return [n for n in (misfit_note(ident), belt_note(ident)) if n]


BELT = ("belt_stiffness", "belt_damping")


def belt_note(ident: Identification) -> str:
    """The belt fit's standing warning (docs/identify.md, "A compliant axis"), else ""."""
    if not any(n in BELT for n in ident.names):
        return ""
    return ("the belt fit is experimental: on oracle logs of one experiment its intervals "
            "held the truth over noise draws (19-20 of 20) when started within -17…+8 % of the "
            "truth, but a far start is only flagged (docs/identify.md, \"A compliant axis\"); "
            "check belt_stiffness with a-axis frf")


EXIT_STOPPED = 1     # a replay helper process died (as a sweep's cluster failing: formats.md)
MISFIT_RATIO = 2.0   # rms residual / noise level above which the fit is said not to explain the log


def misfit_note(ident: Identification) -> str:
    """A warning when the residual is well above the log's noise level, else ""."""
    ratio = ident.rms_residual_rad / ident.noise_rad if ident.noise_rad > 0 else math.inf
    if ratio <= MISFIT_RATIO:
        return ""
    return (f"the rms residual is {ratio:.3g} times the noise level: the model does not "
            "explain this log fully (unmodelled friction, a torque offset, a jittered time "
            "base?) and the intervals are optimistic")


def main(args) -> int:
    """The ``a-axis identify`` command (twin/cli.py parses the arguments)."""
    from pathlib import Path

    import sys

    import numpy as np

    from twin import checks
    from twin.errors import ScenarioError
    from twin.studies.identify import identify, parse_fit
    from twin.studies.identify_log import read_log
    from twin.studies.identify_pool import PoolFailure
    from twin.outputs.report import EXIT_INTERRUPTED, EXIT_OK, cannot_write, one_line
    from twin.core.scenario import Scenario, load_scenario

    log = read_log(args.log)
    names = parse_fit(args.fit, log.source)
    base = load_scenario(args.base) if args.base else Scenario("identify")
    window = args.window           # None: identify's default (shorter behind a belt)
    if window is not None and not (window > 0 and window < float("inf")):
        raise ScenarioError("--window", f"must be a positive number of seconds, got {window!r}",
                            log.source)
    workers = checks.workers(args.workers, "--workers", log.source)
    out = checks.out_dir(args.out, Path("runs") / "identify" / Path(args.log).stem, OUTPUTS,
                         "--out", log.source)
    try:
        ident = identify(log, names, base, window, workers)
    except ScenarioError:
        raise
    except PoolFailure as e:
        print(f"error: {log.source}: fit: {one_line(e)}; nothing written (the set in {out}/ "
              "is as it was)", file=sys.stderr)
        return EXIT_STOPPED
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        # what the optimizer cannot digest (residuals that overflow, an SVD that does not
        # converge) is the log's: one line, nothing written
        raise ScenarioError("fit", f"this log cannot be fitted ({type(e).__name__}: {e})",
                            log.source) from None
    except KeyboardInterrupt:
        print(f"interrupted: the fit of {log.source} was stopped; nothing written (the set in "
              f"{out}/ is as it was)", file=sys.stderr)
        return EXIT_INTERRUPTED
    try:
        write_outputs(ident, out)
    except OSError as e:
        return cannot_write(e, out)
    print(f"{log.source}: identified {', '.join(names)}")
    for line in summary_lines(ident):
        print(line)
    print(f"  outputs in {out}/")
    return EXIT_OK
