"""``a-axis bench``, the work at scale, each figure against MuJoCo's bare stepping measured in the
same invocation (the floor: the fused A-axis model, RK4, stepped by ``mj_step`` alone):

- sweep: runs per wall s of 1 s TSMC-sat runs on perturbed plants (μ, load mass, J_s drawn
  as in scenarios/sweeps/robustness.toml) on a LocalCluster, with 1 worker and one per core,
  and the efficiency with every worker: those runs/s over the floor's, the rate at which the
  same workers step the model bare for 1 s runs (measured on every worker at once, before
  and after the sweep, as busy as the sweep found them); cluster start-up excluded.
- identify: the wall time of ``a-axis identify``'s fit of a 20 s log at 1 kHz (4 parameters,
  the twin's own excitation experiment on a perturbed plant, encoder noise), over stepping
  that log once bare (1 ms steps, its replay's physics step).
- peak memory: the peak RSS of ``a-axis run`` (fresh processes) of a long and a 10× longer
  run of the TSMC-sat sine, and their ratio.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from twin.resources import scenario_dir

TSMC_SAT = scenario_dir("paper") / "sine_tsmc_sat.toml"
SWEEP_RUNS = 400          # runs of the throughput sweep
SWEEP_DURATION = 1.0      # s simulated per run
PERTURBED = ('"plant.mu" = {dist = "uniform", low = 0.10, high = 0.20}\n'
             '"plant.load_mass" = {dist = "uniform", low = 10.0, high = 30.0}\n'
             '"plant.J_s" = {dist = "uniform", low = 5.28, high = 7.92}\n')
FLOOR_S = 1.0             # s of bare stepping per worker for the floor
IDENTIFY_LOG_S, IDENTIFY_DT = 20.0, 0.001
TRUTH = {"mu": 0.13, "J_s": 7.5, "load_mass": 23.0, "viscous": 4.0}


def bare_stepping(prep):
    """A function stepping the run's compiled model bare: ``mujoco.mj_step(model, data, n)``
    from x0, the same integrator, step and step count, on a data of its own (what the
    overhead ratios divide by; tools/fsmc_percall.py times it on other clocks)."""
    import mujoco
    sim = prep.scenario.sim
    model = prep.plant.model
    data = mujoco.MjData(model)
    model.opt.timestep = sim.dt_physics

    def bare():
        mujoco.mj_resetData(model, data)
        data.qpos[prep.plant.qadr] = sim.x0[0]
        mujoco.mj_step(model, data, sim.n_steps)
    return bare


def bare_rate(raw: dict, seconds: float = FLOOR_S) -> float:
    """(On a worker) runs of the scenario ``raw`` stepped bare per wall s."""
    from twin.core.runner import prepare
    from twin.core.scenario import from_dict
    bare = bare_stepping(prepare(from_dict(raw)))
    bare()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        bare()
        n += 1
    return n / (time.perf_counter() - t0)


def _floor(client, raw: dict) -> float:
    """Bare-stepping runs per s of every worker at once, summed."""
    futs = [client.submit(bare_rate, raw, pure=False, workers=[w]) for w in client.nthreads()]
    return sum(f.result() for f in futs)


def _sweep_tasks(tmp: str) -> dict:
    from twin.core.scenario import read_toml, to_toml
    from twin.studies.sweep_file import load_sweep
    base = read_toml(TSMC_SAT)
    base.pop("expect", None)
    base.update(name="bench_sweep_base", metrics={"settle_time": 0.5})
    base["sim"]["duration"] = SWEEP_DURATION
    Path(tmp, "base.toml").write_text(to_toml(base), encoding="utf-8")
    Path(tmp, "sweep.toml").write_text(f'name = "bench"\nbase = "base.toml"\nruns = '
                                       f'{SWEEP_RUNS}\nseed = 0\n[vary]\n{PERTURBED}',
                                       encoding="utf-8")
    sw = load_sweep(Path(tmp, "sweep.toml"))
    return {r: sw.scenario_raw(sw.values(r)) for r in range(sw.n_runs)}


def sweep_throughput(workers_all: int) -> dict:
    from twin.studies.sweep_dask import dask_client, execute

    out = {}
    with tempfile.TemporaryDirectory(prefix="a-axis-bench-") as tmp:
        tasks = _sweep_tasks(tmp)
        for label, n in (("1_worker", 1), ("all_workers", workers_all)):
            t0 = time.perf_counter()
            with dask_client(None, n) as client:
                t1 = time.perf_counter()
                execute(client, {r: tasks[r] for r in list(tasks)[:4 * n]}, lambda r, m: None)
                t2 = time.perf_counter()   # warm-up done: every worker has imported the twin
                floor0 = _floor(client, tasks[0])
                t3 = time.perf_counter()
                execute(client, tasks, lambda r, m: None)
                t4 = time.perf_counter()
                floor = 0.5 * (floor0 + _floor(client, tasks[0]))
            rps = len(tasks) / (t4 - t3)
            out[f"sweep_runs_per_second_{label}"] = rps
            out[f"sweep_startup_s_{label}"] = (t1 - t0) + (t2 - t1)
            out[f"sweep_floor_runs_per_second_{label}"] = floor
            out[f"sweep_efficiency_{label}"] = rps / floor
        out.update(sweep_runs=len(tasks), sweep_run_duration_s=SWEEP_DURATION,
                   sweep_workers_all=workers_all)
    return out


def _identify_log():
    """The excitation experiment replayed on a perturbed plant at 1 kHz, θ with encoder-like
    noise: (Log, the bare-stepping function of its length)."""
    import numpy as np

    from twin.core.runner import prepare, run
    from twin.core.scenario import from_dict
    from twin.studies.excite import design
    from twin.studies.identify_log import Log
    raw = design(IDENTIFY_LOG_S)
    raw.update(name="bench_identify", plant=dict(TRUTH), metrics={})
    raw["sim"] = {**raw.get("sim", {}), "duration": IDENTIFY_LOG_S,
                  "dt_control": IDENTIFY_DT, "dt_physics": IDENTIFY_DT}
    raw["sensors"] = {"encoder_step_deg": 0}
    prep = prepare(from_dict(raw))
    res = run(prep)
    k = len(res.t_control)
    t = np.asarray(res.t_control)
    i = np.searchsorted(res.t, t - 1e-12)
    theta = res.theta[i] + np.random.default_rng(1).normal(0.0, 1e-5, k)
    log = Log(t, np.asarray(res.tau_cmd[:k]), theta, None, 0.0, "bench")
    return log, bare_stepping(prep)


def identify_ratio() -> dict:
    from twin.studies.identify import identify
    log, bare = _identify_log()
    bare()
    bare_s = min(_timed(bare) for _ in range(3))
    t = time.perf_counter()
    fit = identify(log)
    wall = time.perf_counter() - t
    bare_s = min([bare_s] + [_timed(bare) for _ in range(3)])
    err = max(abs(fit.value[n] - v) / v for n, v in TRUTH.items())
    return {"identify_wall_time_s": wall, "identify_bare_wall_time_s": bare_s,
            "identify_ratio": wall / bare_s, "identify_log_s": IDENTIFY_LOG_S,
            "identify_nfev": fit.nfev, "identify_njev": fit.njev,
            "identify_max_rel_error": err}


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


# The child's own peak: VmHWM of /proc/self/status (Linux) is its address space's high-water
# mark. ru_maxrss is not: Linux carries it across exec from the forked copy of the parent, so
# a child of a bench that has just run the sweep reported the bench's ~480 MB, not its own.
_PEAK = ("import resource, sys; from twin.cli import main; code = main(sys.argv[1:]); "
         "hwm = [int(ln.split()[1]) for ln in open('/proc/self/status') "
         "if ln.startswith('VmHWM:')] if sys.platform.startswith('linux') else []; "
         "print('PEAK_KB', hwm[0] if hwm else "
         "resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); "
         "sys.exit(code)")


def peak_rss_mb(duration: float) -> float:
    """Peak RSS (MB) of ``a-axis run`` of the TSMC-sat sine for ``duration`` s, fresh process."""
    with tempfile.TemporaryDirectory(prefix="a-axis-bench-") as tmp:
        p = subprocess.run([sys.executable, "-c", _PEAK, "run", str(TSMC_SAT), "--duration",
                            f"{duration:g}", "--set",
                            f"metrics.settle_time={min(2.0, duration / 4):g}", "--out", tmp], capture_output=True, text=True)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("PEAK_KB")]
    if p.returncode not in (0, 4) or not lines:
        raise RuntimeError(f"a-axis run --duration {duration:g} failed: {p.stderr[-500:]}")
    return int(lines[-1].split()[1]) / 1024.0


def peak_memory(short: float) -> dict:
    """Peak RSS of a run of ``short`` s and of one 10× longer."""
    a, b = peak_rss_mb(short), peak_rss_mb(10 * short)
    return {"memory_short_s": short, "memory_long_s": 10 * short, "memory_short_mb": a,
            "memory_long_mb": b, "memory_ratio": b / a}


def report_lines(r: dict) -> list[str]:
    """The report's lines of these figures (None: skipped)."""
    L = []
    if r.get("sweep_runs_per_second_1_worker") is None:
        L.append("sweep throughput: skipped (--quick)")
    else:
        L += [f"sweep throughput ({r['sweep_runs']} TSMC-sat runs of "
              f"{r['sweep_run_duration_s']:g} s on perturbed plants, cluster start-up "
              "excluded):",
              f"  1 worker               {r['sweep_runs_per_second_1_worker']:10.1f} runs/s "
              f"({r['sweep_efficiency_1_worker']:.1%} of bare stepping, "
              f"start-up {r['sweep_startup_s_1_worker']:.1f} s)",
              f"  {r['sweep_workers_all']} workers              "
              f"{r['sweep_runs_per_second_all_workers']:10.1f} runs/s "
              f"({r['sweep_efficiency_all_workers']:.1%} of bare stepping on "
              f"{r['sweep_workers_all']} workers: "
              f"{r['sweep_floor_runs_per_second_all_workers']:.0f} runs/s, "
              f"start-up {r['sweep_startup_s_all_workers']:.1f} s)"]
    if r.get("identify_ratio") is None:
        L.append("identify: skipped (--quick)")
    else:
        L.append(f"identify ({r['identify_log_s']:g} s log at 1 kHz, 4 parameters): "
                 f"{r['identify_wall_time_s']:.1f} s = {r['identify_ratio']:.0f} × stepping "
                 f"the log once bare ({r['identify_nfev']} residuals, {r['identify_njev']} "
                 f"Jacobians; worst relative error {r['identify_max_rel_error']:.1%})")
    L.append(f"peak memory of a-axis run: {r['memory_long_mb']:.0f} MB at "
             f"{r['memory_long_s']:g} s against {r['memory_short_mb']:.0f} MB at "
             f"{r['memory_short_s']:g} s ({r['memory_ratio']:.2f} ×)")
    return L

