"""Figures of runs (matplotlib, headless Agg), drawn from Results: nothing re-simulates."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from twin.outputs.files import write_atomic  # noqa: E402


def png(fig, dpi: int = 110) -> bytes:
    """The figure as PNG bytes (and closed): for an output set (twin.outputs.output_set)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def save(fig, path: str | Path, dpi: int = 110) -> Path:
    return write_atomic(path, png(fig, dpi))


def run_figure(result, title: str | None = None):
    """Like the paper's figs. 7–15: tracking and error, speed error, control input; and for
    controllers with internal signals (FSMC: s, θ_p) a fourth panel."""
    sc = result.scenario
    sig = result.signals
    extra = [k for k in ("s", "theta_p1", "theta_p2") if k in sig]
    n = 4 if extra else 3
    fig, ax = plt.subplots(n, 1, figsize=(8, 2.3 * n), sharex=True)
    t = result.t
    ax[0].plot(t, result.theta_ref, color="0.6", lw=2, label="x_d (reference)")
    ax[0].plot(t, result.theta, color="C0", lw=1, label="θ (twin)")
    ax[0].set_ylabel("angle (rad)")
    ax[0].legend(loc="upper right", fontsize=8)
    axe = ax[0].twinx()
    axe.plot(t, result.error, color="C3", lw=0.8, label="e = θ − x_d")
    axe.set_ylabel("error e (rad)", color="C3")
    _settle_band(ax[0], sc.metrics.settle_time)
    w = t >= sc.metrics.settle_time
    if w.any():
        lim = np.nanmax(np.abs(result.error[w])) * 1.5 or 1e-6
        axe.set_ylim(-lim, lim)
    ax[1].plot(t, result.speed_error, color="C2", lw=0.8)
    ax[1].set_ylabel("speed error (rad/s)")
    if w.any():
        lim = np.nanmax(np.abs(result.speed_error[w])) * 1.5 or 1e-6
        ax[1].set_ylim(-lim, lim)
    _settle_band(ax[1], sc.metrics.settle_time)
    ax[2].step(t, result.tau_m, where="post", color="C1", lw=0.8)
    ax[2].set_ylabel("motor torque τ_m (Nm)")
    if extra:
        tc = result.t_control
        if "s" in sig:
            ax[3].plot(tc, sig["s"], color="C4", lw=0.8, label="s (rad/s)")
            ax[3].set_ylabel("sliding variable s")
        other = [k for k in extra if k != "s"]
        if other:
            a2 = ax[3].twinx()
            for k, c in zip(other, ("C5", "C6")):
                a2.plot(tc, sig[k], color=c, lw=1, label=k)
            a2.set_ylabel("θ_p")
            a2.legend(loc="upper right", fontsize=8)
    ax[-1].set_xlabel("time t (s)")
    fig.suptitle(title or f"{sc.name} ({sc.controller.kind})", fontsize=11)
    fig.tight_layout()
    return fig


def _settle_band(ax, t_settle: float) -> None:
    if t_settle > 0:
        ax.axvspan(0, t_settle, color="0.92", zorder=-1)


def comparison_figure(rows: list[dict]):
    """Bar chart, log scale: displacement error, speed error of the twin beside the paper."""
    labels = [r["label"] for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(1, 3, figsize=(13, 4.2))
    series = [
        ("displacement error (rad)", [("twin, machine", "twin_disp", "C0"),
                                      ("twin, idealised", "twin_sim", "C9"),
                                      ("paper, experiment", "paper_disp", "C3"),
                                      ("paper, simulation", "paper_sim", "C1")]),
        ("speed error (rad/s)", [("twin, machine", "twin_speed", "C0"),
                                 ("paper, experiment", "paper_speed", "C3")]),
        ("chattering (Nm/s)", [("twin, machine", "twin_chat", "C0"),
                               ("twin, idealised", "twin_sim_chat", "C9")]),
    ]
    for a, (title, ss) in zip(ax, series):
        wdt = 0.8 / len(ss)
        for j, (name, key, color) in enumerate(ss):
            vals = [r.get(key) if isinstance(r.get(key), (int, float)) else np.nan for r in rows]
            a.bar(x + (j - (len(ss) - 1) / 2) * wdt, vals, wdt, label=name, color=color)
        a.set_yscale("log")
        a.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
        a.set_title(title, fontsize=10)
        a.legend(fontsize=7)
        a.grid(axis="y", which="both", alpha=0.3)
    fig.suptitle("A-axis twin vs. the paper (sine x_d = 0.5 sin(πt); max |error| for t ≥ 2 s)",
                 fontsize=11)
    fig.tight_layout()
    return fig


def sweep_figures(name: str, groups: dict, metrics: tuple, params: list, units: dict,
                  fig_dir: str | Path) -> list[tuple[str, str]]:
    """A sweep's figures: ``box_metrics.png`` (the distribution of each metric per controller)
    and ``scatter_<key>.png`` (each metric against each numeric varied key, coloured by
    controller). ``groups[controller][column]`` holds one value per run with status ok, the
    columns of a controller aligned (NaN where missing). Returns (title, path relative to the
    sweep's directory) of each figure written."""
    fig_dir = Path(fig_dir)
    names = list(groups)
    colors = {k: plt.cm.tab10(i % 10) for i, k in enumerate(names)}
    made = []

    def col(k, c):
        return np.asarray(groups[k].get(c, np.zeros(0)), dtype=float)

    def logscale(ax, arrays):
        allv = np.concatenate([a for a in arrays if len(a)] or [np.zeros(0)])
        if len(allv) and np.all(allv > 0) and allv.max() / allv.min() > 30:
            ax.set_yscale("log")

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    for ax, m in zip(axes.flat, metrics):
        data = [col(k, m)[np.isfinite(col(k, m))] for k in names]
        keep = [i for i, d in enumerate(data) if len(d)]
        if keep:
            bp = ax.boxplot([data[i] for i in keep], patch_artist=True)
            ax.set_xticks(range(1, len(keep) + 1), [names[i] for i in keep])
            for patch, i in zip(bp["boxes"], keep):
                patch.set_facecolor(colors[names[i]])
                patch.set_alpha(0.6)
            logscale(ax, data)
        ax.set_title(m)
        ax.set_ylabel(f"{m} ({units.get(m, '')})")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"{name}: distribution per controller (runs with status ok)")
    fig.tight_layout()
    save(fig, fig_dir / "box_metrics.png", dpi=90)
    made.append(("Distribution of each metric per controller", "figures/box_metrics.png"))

    for p in params:
        fig, axes = plt.subplots(2, 2, figsize=(11, 8))
        for ax, m in zip(axes.flat, metrics):
            arrays = []
            for k in names:
                x, y = col(k, p), col(k, m)
                ok = np.isfinite(x) & np.isfinite(y)
                if ok.any():
                    ax.scatter(x[ok], y[ok], s=10, color=colors[k], label=k, alpha=0.7)
                    arrays.append(y[ok])
            logscale(ax, arrays)
            ax.set_xlabel(f"{p} ({units[p]})" if units.get(p) else p)
            ax.set_ylabel(f"{m} ({units.get(m, '')})")
            ax.grid(True, which="both", alpha=0.3)
        handles, labels = axes.flat[0].get_legend_handles_labels()
        if handles:
            fig.legend(handles, labels, loc="lower center", ncol=len(labels), frameon=False)
        fig.suptitle(f"{name}: metrics against {p} (runs with status ok)")
        fig.tight_layout(rect=(0, 0.04, 1, 1))
        fname = "scatter_" + "".join(c if c.isalnum() or c in "_-" else "_" for c in p) + ".png"
        save(fig, fig_dir / fname, dpi=90)
        made.append((f"Metrics against {p}", f"figures/{fname}"))
    return made
