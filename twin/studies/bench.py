"""``a-axis bench``: the performance figures of docs/formats.md, measured in one invocation.

- ``real_time_factor``: simulated s per wall s of the 10 s FSMC sine run
  (scenarios/paper/sine_fsmc.toml, default settings, this process), best of a few repetitions;
  the wall time is the whole ``runner.run`` call (controller, mode logic, arrays, Result).
- ``overhead_ratio``: that wall time over the wall time of ``mujoco.mj_step(model, data, n)``
  on the same compiled model (same integrator, timestep and step count), best of as many.
- ``steps_per_second``: physics steps of that run per wall second; ``open_loop_*`` the same
  for a 10 s open-loop run (no controller cost: the runner's own per-step cost).
- per controller (the paper's sine scenarios, PID, TSMC sign/sat, FSMC literal and
  ``worm_layer``): the run's wall time over bare MuJoCo stepping of the same model, and the
  real-time factor; and the cost of one control period through ``Twin.step`` in a loop written
  by hand (what a Gymnasium agent or an OPC UA client does) against the same period inside
  ``runner.run`` (which also builds the Result).
- recording (the Rerun .rrd of that run, ``twin.outputs.recording.write_rrd``): in this process, its
  best wall time against the run's (``runner.run``) and against ``runner.simulate`` (compile
  + run); and from the command line, the median wall time of ``a-axis run`` of that scenario
  with and without ``--rrd`` (fresh processes, interleaved: start-up and imports included).
- streaming (``twin.faces.live``): that run streamed to rerun's own server (started here, loopback)
  and also to an .rrd, best wall time (run, batches, final flush) against the plain run.
- real time: a ``--realtime 1`` run of that scenario (10 s; 2 s with --quick): lateness of
  its control periods (max, p99), overruns, the factor achieved.
- at scale (twin/studies/bench_scale.py), each against bare stepping measured here: sweep
  throughput and efficiency of 1 s runs on perturbed plants (1 worker, one per core; skipped
  in --quick), identify of a 20 s log at 1 kHz (skipped in --quick), and the peak memory of
  ``a-axis run`` at 400 s against 4000 s (20 s against 200 s with --quick).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from twin.resources import scenario_dir
from twin.studies.bench_scale import (bare_stepping, identify_ratio, peak_memory,  # noqa: F401
                                      report_lines, sweep_throughput)

FSMC_SINE = scenario_dir("paper") / "sine_fsmc.toml"


def _best(fn, reps: int) -> float:
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def closed_loop(reps: int) -> dict:
    import mujoco
    from twin.core.runner import prepare, run
    from twin.core.scenario import load_scenario

    prep = prepare(load_scenario(FSMC_SINE))
    sim = prep.scenario.sim
    run(prep)                                     # warm-up (first-call costs, caches)
    wall = _best(lambda: run(prep), reps)
    n = sim.n_steps
    bare = bare_stepping(prep)                    # the same compiled model, bare
    bare()
    bare_wall = _best(bare, reps)
    integ = mujoco.mjtIntegrator(prep.plant.model.opt.integrator).name
    return {"real_time_factor": sim.duration / wall, "overhead_ratio": wall / bare_wall,
            "steps_per_second": n / wall, "run_wall_time_s": wall, "bare_wall_time_s": bare_wall,
            "bare_steps_per_second": n / bare_wall, "n_steps": n, "dt_physics": sim.dt_physics,
            "duration_s": sim.duration, "integrator": integ, "scenario": str(FSMC_SINE.name)}


PAPER = scenario_dir("paper")
CONTROLLER_RUNS = ("sine_pid", "sine_tsmc_sign", "sine_tsmc_sat", "sine_fsmc",
                   "sine_fsmc_worm_layer", "sine_fsmc_robust")


def per_controller(reps: int) -> dict:
    from twin.core.runner import prepare, run
    from twin.core.scenario import load_scenario
    from twin.core.loop import ClosedLoop
    from twin.core.twin import Twin

    out = {}
    for name in CONTROLLER_RUNS:
        prep = prepare(load_scenario(PAPER / f"{name}.toml"))
        run(prep)
        stepping = bare_stepping(prep)
        stepping()
        wall = bare = float("inf")
        for _ in range(reps):      # interleaved with the bare stepping it is compared with
            wall = min(wall, _best(lambda: run(prep), 1))
            bare = min(bare, _best(stepping, 1))
        out[f"{name}_overhead_ratio"] = wall / bare
        out[f"{name}_real_time_factor"] = prep.scenario.sim.duration / wall
    # one control period by hand over Twin.step, against the same period inside runner.run
    prep = prepare(load_scenario(PAPER / "sine_tsmc_sat.toml"))
    loop, ctrl = ClosedLoop(Twin(prep.scenario, prep.plant)), prep.controller
    twin = loop.twin

    def by_hand():
        obs = loop.reset()
        ctrl.reset()
        while not loop.done:
            obs = loop.step(ctrl(obs.t, obs.measurement))
    by_hand()
    run(prep)
    periods = twin.n_control
    hand = inside = float("inf")
    for _ in range(3 * reps):      # interleaved, so that a busy machine affects both alike
        hand = min(hand, _best(by_hand, 1))
        inside = min(inside, _best(lambda: run(prep), 1))
    out.update(twin_step_us_per_period=hand / periods * 1e6,
               run_us_per_period=inside / periods * 1e6, twin_step_vs_run=hand / inside)
    return out


def open_loop(reps: int) -> dict:
    from twin.core.runner import prepare, run
    from twin.core.scenario import from_dict, read_toml

    raw = read_toml(FSMC_SINE)
    raw["name"] = "bench_open_loop"
    # ±3 Nm alternating every second: the mesh goes through fwd, back and stops
    raw["controller"] = {"kind": "open_loop",
                         "torque": [[float(k), -3.0 if k % 2 == 0 else 3.0] for k in range(10)]}
    prep = prepare(from_dict(raw))
    run(prep)
    wall = _best(lambda: run(prep), reps)
    n = prep.scenario.sim.n_steps
    return {"open_loop_steps_per_second": n / wall,
            "open_loop_real_time_factor": prep.scenario.sim.duration / wall}


def recording(reps: int, cli_reps: int) -> dict:
    import statistics
    import subprocess

    from twin.outputs.recording import write_rrd
    from twin.core.runner import prepare, run, simulate
    from twin.core.scenario import load_scenario

    sc = load_scenario(FSMC_SINE)
    prep = prepare(sc)
    result = run(prep)
    out = {}
    with tempfile.TemporaryDirectory(prefix="a-axis-bench-") as tmp:
        rrd = Path(tmp, "run.rrd")
        write_rrd(result, rrd)                    # warm-up (caches: scene, blueprint)
        out["recording_wall_time_s"] = rec = _best(lambda: write_rrd(result, rrd), reps)
        out["recording_bytes"] = rrd.stat().st_size
        run_wall = _best(lambda: run(prep), reps)
        sim_wall = _best(lambda: simulate(sc), reps)
        out.update(recording_vs_run=rec / run_wall, recording_vs_simulate=rec / sim_wall,
                   recording_run_wall_time_s=run_wall, recording_simulate_wall_time_s=sim_wall)
        # a-axis run from fresh processes, with and without --rrd, interleaved
        cmd = [sys.executable, "-m", "twin.cli", "run", str(FSMC_SINE), "--out",
               str(Path(tmp, "out"))]
        walls = {"plain": [], "rrd": []}
        for _ in range(cli_reps):
            for kind, extra in (("plain", []), ("rrd", ["--rrd", str(rrd)])):
                t = time.perf_counter()
                proc = subprocess.run(cmd + extra, capture_output=True)
                walls[kind].append(time.perf_counter() - t)
                if proc.returncode not in (0, 4):
                    raise RuntimeError(f"a-axis run failed: {proc.stderr.decode()[-500:]}")
        plain, with_rrd = (statistics.median(walls[k]) for k in ("plain", "rrd"))
        out.update(cli_run_wall_time_s=plain, cli_run_rrd_wall_time_s=with_rrd,
                   cli_recording_overhead=with_rrd / plain - 1, cli_repetitions=cli_reps)
    return out


def _rerun_server(port: int, save: Path):
    """rerun's own headless gRPC server on the loopback interface, saving what it gets."""
    import socket
    import subprocess
    proc = subprocess.Popen([str(Path(sys.executable).with_name("rerun")), "--bind",
                             "127.0.0.1", "--port", str(port), "--save", str(save)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "RERUN_ANALYTICS": "0"})
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError("rerun's server did not start")


def streaming(reps: int) -> dict:
    """The 10 s run streamed live to rerun's own server (another process on this machine),
    in this process: the run's wall time with the streaming observer (rows kept per control
    period, sent in batches) and the final flush, against the plain run; also with --rrd."""
    import signal
    import socket

    from twin.faces.live import LiveRun, Sinks, open_recording, plots_of
    from twin.outputs.recording import FLUSH_TIMEOUT_S, disconnect, blueprint, layout
    from twin.core.runner import prepare, run
    from twin.core.scenario import load_scenario

    prep = prepare(load_scenario(FSMC_SINE))
    bp = blueprint(layout(plots_of(prep)))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = {}
    with tempfile.TemporaryDirectory(prefix="a-axis-bench-") as tmp:
        server = _rerun_server(port, Path(tmp, "live.rrd"))
        try:
            url = f"rerun+http://127.0.0.1:{port}/proxy"

            def streamed(rrd=None):
                rec, rrd_file, _ = open_recording(Sinks(connect=url, rrd=rrd), bp)
                obs = LiveRun(prep, rec, None, rrd_file)
                t = time.perf_counter()
                result = run(prep, observer=obs)
                obs.finish(result)
                rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
                wall = time.perf_counter() - t
                if rrd_file is not None:
                    t = time.perf_counter()
                    rrd_file.close(rec)
                    wall += time.perf_counter() - t
                else:
                    disconnect(rec, FLUSH_TIMEOUT_S)
                return wall

            def plain_run():
                t = time.perf_counter()
                run(prep)
                return time.perf_counter() - t

            streamed()                                  # warm-up
            walls = {"plain": [], "live": [], "live_rrd": []}
            for _ in range(reps):        # interleaved: the machine's speed drifts
                walls["plain"].append(plain_run())
                walls["live"].append(streamed())
                walls["live_rrd"].append(streamed(Path(tmp, "run.rrd")))
            plain, live, live_rrd = (min(walls[k]) for k in ("plain", "live", "live_rrd"))
        finally:
            server.send_signal(signal.SIGINT)          # it ignores SIGTERM
            try:
                server.wait(timeout=30)
            except Exception:
                server.kill()
    out.update(streaming_run_wall_time_s=live, streaming_rrd_run_wall_time_s=live_rrd,
               streaming_plain_run_wall_time_s=plain, streaming_added_s=live - plain,
               streaming_rrd_added_s=live_rrd - plain)
    return out


def realtime(duration: float) -> dict:
    """A --realtime 1 run of the FSMC sine of ``duration`` s (this process): the lateness of
    its control periods (max, p99), overruns and the factor achieved."""
    from twin.faces.live import LiveRun
    from twin.faces.realtime import Pacer
    from twin.core.runner import prepare, run
    from twin.core.scenario import load_scenario

    prep = prepare(load_scenario(FSMC_SINE, {"sim.duration": duration,
                                             "metrics.settle_time": min(2.0, duration / 4)}))
    pacer = Pacer(1.0)
    run(prep, observer=LiveRun(prep, None, pacer))
    m = pacer.metrics()
    return {"realtime_duration_s": duration, "realtime_lateness_max_s": m["lateness_max_s"],
            "realtime_lateness_p99_s": m["lateness_p99_s"], "realtime_overruns": m["overruns"],
            "realtime_periods": m["paced_periods"],
            "realtime_factor_achieved": m["real_time_factor"]}


def measure(quick: bool = False) -> dict:
    import mujoco
    reps = 2 if quick else 5
    res = {"quick": quick, "repetitions": reps}
    res.update(closed_loop(reps))
    res.update(open_loop(reps))
    res.update(per_controller(reps))
    res.update(recording(reps, 2 if quick else 7))
    res.update(streaming(reps))
    res.update(realtime(2.0 if quick else 10.0))
    if quick:
        res.update(sweep_runs_per_second_1_worker=None, sweep_runs_per_second_all_workers=None,
                   identify_ratio=None)
    else:
        res.update(sweep_throughput(os.cpu_count() or 1))
        res.update(identify_ratio())
    res.update(peak_memory(20.0 if quick else 400.0))
    res.update(cpu_count=os.cpu_count(), python=platform.python_version(),
               mujoco=mujoco.__version__, machine=platform.machine())
    return res


def report(r: dict) -> str:
    L = [f"a-axis bench ({'quick, ' if r['quick'] else ''}best of {r['repetitions']}; "
         f"python {r['python']}, mujoco {r['mujoco']}, {r['cpu_count']} cores)",
         f"closed loop: {r['scenario']} ({r['duration_s']:g} s simulated, {r['n_steps']} steps "
         f"of {r['dt_physics'] * 1e3:g} ms, {r['integrator']})",
         f"  real_time_factor       {r['real_time_factor']:10.1f} simulated s / wall s",
         f"  wall time              {r['run_wall_time_s'] * 1e3:10.1f} ms",
         f"  steps_per_second       {r['steps_per_second']:10.0f} steps/s",
         f"  bare mj_step           {r['bare_wall_time_s'] * 1e3:10.2f} ms "
         f"({r['bare_steps_per_second']:.0f} steps/s)",
         f"  overhead_ratio         {r['overhead_ratio']:10.1f} × bare MuJoCo",
         "open loop (10 s, scheduled torque):",
         f"  steps_per_second       {r['open_loop_steps_per_second']:10.0f} steps/s",
         f"  real_time_factor       {r['open_loop_real_time_factor']:10.1f} simulated s / wall s"]
    L.append("per controller (10 s paper sine runs, wall time over bare mj_step of the model):")
    for name in CONTROLLER_RUNS:
        L.append(f"  {name:22s} {r[f'{name}_overhead_ratio']:10.2f} × bare MuJoCo "
                 f"(real-time factor {r[f'{name}_real_time_factor']:.0f})")
    L += [f"  Twin.step by hand      {r['twin_step_us_per_period']:10.2f} µs a control period "
          f"(inside runner.run {r['run_us_per_period']:.2f} µs: "
          f"{r['twin_step_vs_run']:.1%})"]
    L += ["recording (Rerun .rrd of the closed-loop run):",
          f"  write_rrd              {r['recording_wall_time_s'] * 1e3:10.1f} ms "
          f"({r['recording_bytes'] / 1e6:.2f} MB)",
          f"  vs the run             {r['recording_vs_run']:10.1%} of runner.run "
          f"({r['recording_run_wall_time_s'] * 1e3:.1f} ms)",
          f"  vs compile + run       {r['recording_vs_simulate']:10.1%} of runner.simulate "
          f"({r['recording_simulate_wall_time_s'] * 1e3:.1f} ms)",
          f"  a-axis run, --rrd      {r['cli_recording_overhead']:+10.1%} wall time "
          f"({r['cli_run_wall_time_s']:.2f} s -> {r['cli_run_rrd_wall_time_s']:.2f} s, "
          f"median of {r['cli_repetitions']}, fresh processes)"]
    L += ["streaming the closed-loop run live (to rerun's own server, loopback, this process):",
          f"  run, streamed          {r['streaming_run_wall_time_s'] * 1e3:10.1f} ms "
          f"(plain run {r['streaming_plain_run_wall_time_s'] * 1e3:.1f} ms, "
          f"{r['streaming_added_s'] * 1e3:+.1f} ms)",
          f"  streamed + .rrd        {r['streaming_rrd_run_wall_time_s'] * 1e3:10.1f} ms "
          f"({r['streaming_rrd_added_s'] * 1e3:+.1f} ms)",
          f"real time (--realtime 1, {r['realtime_duration_s']:g} s run, "
          f"{r['realtime_periods']} control periods):",
          f"  lateness p99           {r['realtime_lateness_p99_s'] * 1e3:10.2f} ms "
          f"(max {r['realtime_lateness_max_s'] * 1e3:.2f} ms, "
          f"{r['realtime_overruns']} overruns)",
          f"  factor achieved        {r['realtime_factor_achieved']:10.4f} simulated s / wall s"]
    L += report_lines(r)
    return "\n".join(L)


def main(args) -> int:
    r = measure(quick=bool(getattr(args, "quick", False)))
    if getattr(args, "json", False):
        print(json.dumps(r))
    else:
        print(report(r))
    sys.stdout.flush()
    return 0
