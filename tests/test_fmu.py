"""The FMI 2.0 co-simulation FMU (twin/faces/fmu.py, twin/faces/fmu_slave.py, ``a-axis fmu``), run with
fmpy: it validates, and its θ on a torque schedule is the θ of ``a-axis run`` with the open-loop
controller on the same schedule; parameters, the cutting-torque input and the embedded
controller give what the twin gives for the same scenario."""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import subprocess
import sys
import types
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")
from fmpy.validation import validate_fmu                # noqa: E402

from twin.cli import main                                      # noqa: E402
from twin.core.runner import simulate                          # noqa: E402
from twin.core.scenario import load_scenario, to_toml          # noqa: E402
from twin.core.twin import Twin                                # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SYSID = ROOT / "scenarios" / "examples" / "open_loop_sysid.toml"
SCHEDULE = [(0.0, 0.0), (0.1, 30.0), (0.3, -10.0), (0.84, -2.0), (1.0, -30.0)]  # s, Nm (its own)
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(*args):
    """``a-axis ARGS`` in this process (the console script's main): its exit status and what
    it wrote on stdout and stderr, as a finished process's. The FMUs it builds run in fresh
    interpreters below (test_the_fmu_runs_on_its_packaged_twin_in_a_fresh_python, ...)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def steps(schedule, name, t_end):
    """An fmpy input signal holding each value from its time on (a repeated time stamp is a
    step: fmpy interpolates linearly between rows)."""
    rows = [(0.0, schedule[0][1])]
    prev = schedule[0][1]
    for t, v in schedule[1:]:
        rows += [(t, prev), (t, v)]
        prev = v
    rows.append((t_end, prev))
    return np.array(rows, dtype=[("time", "f8"), (name, "f8")])


def at_times(result_t, rows_t, values):
    """The physics rows at the FMU's communication times."""
    idx = np.searchsorted(rows_t, np.asarray(result_t) - 1e-9)
    assert np.allclose(rows_t[idx], result_t, atol=1e-12, rtol=0)
    return values[idx]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("fmu")
    r = cli("fmu", str(SYSID), "-o", str(d / "AAxis.fmu"))
    assert r.returncode == 0, r.stderr
    assert "AAxis.fmu" in r.stdout
    run = cli("run", str(SYSID), "--out", str(d / "run"))
    assert run.returncode == 0, run.stderr
    ts = np.genfromtxt(d / "run" / "timeseries.csv", delimiter=",", names=True, dtype=None,
                       encoding="utf-8")
    return d / "AAxis.fmu", ts


def test_the_fmu_validates(built):
    fmu, _ = built
    assert validate_fmu(str(fmu)) == []


@pytest.mark.parametrize("interval", [0.005, 0.01, 0.02, 0.04])   # 1, 2, 4, 8 physics steps
def test_the_fmu_on_a_torque_schedule_gives_the_theta_of_a_axis_run(built, interval):
    fmu, ts = built
    r = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=1.2, output_interval=interval,
                          input=steps(SCHEDULE, "tau_m", 1.2),
                          output=["theta", "theta_dot", "theta_meas", "mode"])
    # off the grid (0.04 s), fmpy adds a communication point at each switch of the input:
    # the FMU then takes steps of other lengths (whole physics steps all the same)
    assert r["time"][-1] == pytest.approx(1.2) and len(r) >= round(1.2 / interval) + 1
    theta = at_times(r["time"], ts["t"], ts["theta"])
    assert np.max(np.abs(r["theta"] - theta)) < 1e-9
    # theta_meas is the encoder's reading now (the run's column holds the control instant's)
    q = math.radians(load_scenario(SYSID).sensors.encoder_step_deg)
    assert np.array_equal(r["theta_meas"], np.floor(np.asarray(r["theta"]) / q + 0.5) * q)
    # the run passes through all three modes of the mesh
    assert {0, 1, 2} <= set(r["mode"].tolist())
    assert np.ptp(r["theta"]) > 0.1


def test_parameters_set_at_initialization_give_the_run_of_the_same_values(built, tmp_path):
    fmu, _ = built
    sets = ["plant.load_mass=12.5", "plant.mu=0.2", "sensors.encoder_step_deg=0.01"]
    run = cli("run", str(SYSID), "--out", str(tmp_path), *sum((["--set", s] for s in sets), []))
    assert run.returncode == 0, run.stderr
    ts = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True, dtype=None,
                       encoding="utf-8")
    r = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=1.2, output_interval=0.01,
                          input=steps(SCHEDULE, "tau_m", 1.2), output=["theta", "theta_meas"],
                          start_values={"plant.load_mass": 12.5, "plant.mu": 0.2,
                                        "sensors.encoder_step_deg": 0.01})
    assert np.max(np.abs(r["theta"] - at_times(r["time"], ts["t"], ts["theta"]))) < 1e-9
    q = math.radians(0.01)
    assert np.allclose(r["theta_meas"] / q, np.round(r["theta_meas"] / q), atol=1e-6)
    # and they changed the run: the default plant gives another θ
    default = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=1.2, output_interval=0.01,
                                input=steps(SCHEDULE, "tau_m", 1.2), output=["theta"])
    assert np.max(np.abs(default["theta"] - r["theta"])) > 1e-3


def test_the_cutting_torque_input_acts_as_the_scenarios_disturbance(built):
    fmu, _ = built
    cut = [(0.0, 0.0), (0.2, 25.0), (0.7, -15.0)]
    sc = load_scenario(SYSID)
    d = sc.to_dict()
    d["disturbance"] = {"kind": "steps", "torque": [list(p) for p in cut]}
    ref = simulate(d)
    sig = steps(SCHEDULE, "tau_m", 1.2)

    def held(schedule, t, after):
        """The value of a held schedule just before t (after=False) or from t on."""
        return [v for t0, v in schedule if (t0 <= t if after else t0 < t)][-1:] or [0.0]

    rows = []
    for t in sorted({t for t, _ in SCHEDULE + cut} | {1.2}):
        if t > 0:   # the value up to t, then (a repeated time stamp) the value from t on
            rows.append((t, *held(SCHEDULE, t, False), *held(cut, t, False)))
        rows.append((t, *held(SCHEDULE, t, True), *held(cut, t, True)))
    both = np.array(rows, dtype=[("time", "f8"), ("tau_m", "f8"), ("tau_cut", "f8")])
    r = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=1.2, output_interval=0.01,
                          input=both, output=["theta"])
    assert np.max(np.abs(r["theta"] - at_times(r["time"], ref.t, ref.theta))) < 1e-9
    plain = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=1.2, output_interval=0.01,
                              input=sig, output=["theta"])
    assert np.max(np.abs(plain["theta"] - r["theta"])) > 1e-3


def test_the_embedded_controller_tracks_the_x_d_input_as_the_scenario_runs(tmp_path):
    d = {"name": "fmu-pid", "sim": {"duration": 1.0, "x0": [0.0, 0.0]},
         "reference": {"kind": "step", "value": 0.2, "at": 0.0},
         "controller": {"kind": "pid"}, "metrics": {"settle_time": 0.5}}
    path = tmp_path / "pid.toml"
    path.write_text(to_toml(d))
    fmu = tmp_path / "pid.fmu"
    r = cli("fmu", str(path), "-o", str(fmu), "--with-controller")
    assert r.returncode == 0, r.stderr
    assert validate_fmu(str(fmu)) == []
    ref = simulate(d)       # the same controller, the reference a constant 0.2 rad from t = 0
    for interval in (0.005, 0.01, 0.03):
        res = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=1.0, output_interval=interval,
                                input=steps([(0.0, 0.2)], "x_d", 1.0), output=["theta", "tau_m"])
        assert np.max(np.abs(res["theta"] - at_times(res["time"], ref.t, ref.theta))) < 1e-9
    assert abs(res["theta"][-1] - 0.2) < abs(0.0 - 0.2)        # on its way to x_d


def test_a_step_that_is_not_a_whole_number_of_physics_steps_is_discarded(built):
    fmu, _ = built
    r = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=0.1, output_interval=0.0075,
                          input=steps([(0.0, 5.0)], "tau_m", 0.1), output=["theta"])
    assert r["time"][-1] == 0.0          # fmpy stops at the refused step (fmi2Discard)
    ok = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=0.1, output_interval=0.0025 * 4,
                           input=steps([(0.0, 5.0)], "tau_m", 0.1), output=["theta"])
    assert ok["time"][-1] == pytest.approx(0.1)


def test_the_model_description_has_units_exact_parameters_and_initial_unknowns(built):
    fmu, _ = built
    root = ET.fromstring(zipfile.ZipFile(fmu).read("modelDescription.xml"))
    svs = {sv.get("name"): sv for sv in root.iter("ScalarVariable")}
    assert {"tau_m", "tau_cut", "theta", "theta_dot", "theta_meas", "mode"} <= set(svs)
    assert svs["theta"].find("Real").get("unit") == "rad"
    assert svs["theta_dot"].find("Real").get("unit") == "rad/s"
    assert svs["tau_m"].find("Real").get("unit") == "N.m"
    assert svs["plant.J_m"].find("Real").get("unit") == "kg.m2"
    units = {u.get("name") for u in root.iter("Unit")}
    assert {"rad", "rad/s", "N.m", "kg.m2"} <= units
    # the start values are the model's, written exactly
    tw = Twin(load_scenario(SYSID))
    for name in ("J_m", "mu", "load_arm"):
        sv = svs[f"plant.{name}"]
        assert sv.get("causality") == "parameter" and sv.get("variability") == "fixed"
        assert float(sv.find("Real").get("start")) == tw.plant.values[name]
    outputs = [i for i, sv in enumerate(root.iter("ScalarVariable"), 1)
               if sv.get("causality") == "output"]
    init = [int(u.get("index")) for u in root.find("ModelStructure/InitialUnknowns")]
    assert init == outputs and len(outputs) == 4


@pytest.mark.parametrize("args, what", [(["-o", "AAxis.zip"], ".fmu"),
                                        (["--set", "sim.duration=inf"], "finite duration")])
def test_fmu_refuses_bad_input_in_one_line(tmp_path, args, what):
    r = cli("fmu", str(SYSID), "-o", str(tmp_path / "AAxis.fmu"), *args)
    assert r.returncode == 2
    assert r.stderr.startswith("error:") and what in r.stderr and len(r.stderr.splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_a_cutting_torque_from_outside_equals_the_scenarios_steps_disturbance():
    sc = {"name": "cut", "sim": {"duration": 1.0, "x0": [0.2, 0.0]},
          "disturbance": {"kind": "steps", "torque": [[0.0, 15.0], [0.5, -40.0]]},
          "sensors": {"velocity": "ideal"}}
    a, b = Twin(sc), Twin({**sc, "disturbance": {"kind": "none"}})
    a.reset()
    b.reset()
    while not a.done:
        t = a.time
        a.step(20.0)
        b.step(20.0, 15.0 if t < 0.5 - 1e-12 else -40.0)
    ha, hb = a.history(), b.history()
    assert np.array_equal(ha["theta"], hb["theta"])
    assert np.array_equal(ha["tau_load"], hb["tau_load"])
    assert np.ptp(ha["theta"]) > 0.1


def test_the_fmu_runs_on_its_packaged_twin_in_a_fresh_python(built, tmp_path):
    # no PYTHONPATH, another directory: the slave imports the copy inside the FMU
    fmu, ts = built
    code = ("import sys, fmpy, numpy as np\n"
            f"inp = np.array([(0.0, 30.0), (0.5, 30.0)], dtype=[('time', 'f8'), ('tau_m', 'f8')])\n"
            f"r = fmpy.simulate_fmu({str(fmu)!r}, stop_time=0.5, output_interval=0.01, input=inp,"
            " output=['theta'])\n"
            "print(repr(float(r['theta'][-1])), sys.modules['twin'].__file__, flush=True)\n"
            # pythonfmu 0.7.0's library frees freed memory at process exit (docs/fmu.md,
            # shown with valgrind), which glibc aborts on now and then: the run and its
            # result are checked, the process's exit handlers skipped
            "import os; os._exit(0)\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                       env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    theta, where = r.stdout.split()[-2:]
    assert Path(where).parts[-3:] == ("resources", "twin", "__init__.py")
    ref = simulate({**load_scenario(SYSID).to_dict(), "controller": {
        "kind": "open_loop", "torque": [[0.0, 30.0]]}, "sim": {"duration": 0.5}})
    assert float(theta) == ref.theta[-1]


# A minimal FMI 2.0 master in C: the FMU from a program that is not Python
C_HOST = r'''
/* A minimal FMI 2.0 co-simulation master in C (no Python of its own). */
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <stdarg.h>
#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    va_list ap; va_start(ap, message);
    fprintf(stderr, "[%d %s] ", (int)status, category); vfprintf(stderr, message, ap);
    fprintf(stderr, "\n"); va_end(ap);
}

#define LOAD(T, name) T name = (T)dlsym(h, #name); if (!name) { fprintf(stderr, "no %s\n", #name); return 3; }

int main(int argc, char **argv) {
    /* argv: library, resource URI, guid, vr tau_m, vr theta, torque (Nm), steps, step size */
    void *h = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!h) { fprintf(stderr, "dlopen: %s\n", dlerror()); return 2; }
    LOAD(fmi2InstantiateTYPE *, fmi2Instantiate)
    LOAD(fmi2SetupExperimentTYPE *, fmi2SetupExperiment)
    LOAD(fmi2EnterInitializationModeTYPE *, fmi2EnterInitializationMode)
    LOAD(fmi2ExitInitializationModeTYPE *, fmi2ExitInitializationMode)
    LOAD(fmi2SetRealTYPE *, fmi2SetReal)
    LOAD(fmi2GetRealTYPE *, fmi2GetReal)
    LOAD(fmi2DoStepTYPE *, fmi2DoStep)
    LOAD(fmi2TerminateTYPE *, fmi2Terminate)
    LOAD(fmi2FreeInstanceTYPE *, fmi2FreeInstance)
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = fmi2Instantiate("a", fmi2CoSimulation, argv[3], argv[2], &cb, fmi2False, fmi2False);
    if (!c) { fprintf(stderr, "instantiate failed\n"); return 4; }
    fmi2ValueReference vr_tau = atoi(argv[4]), vr_th = atoi(argv[5]);
    double tau = atof(argv[6]), hstep = atof(argv[8]);
    int n = atoi(argv[7]);
    if (fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2True, n * hstep) > fmi2Warning) return 5;
    if (fmi2EnterInitializationMode(c) > fmi2Warning || fmi2ExitInitializationMode(c) > fmi2Warning) return 6;
    double t = 0.0, th;
    for (int k = 0; k < n; k++) {
        fmi2SetReal(c, &vr_tau, 1, &tau);
        if (fmi2DoStep(c, t, hstep, fmi2True) > fmi2Warning) { fprintf(stderr, "doStep failed\n"); return 7; }
        t += hstep;
        fmi2GetReal(c, &vr_th, 1, &th);
        printf("%.17g %.17g\n", t, th);
    }
    fmi2Terminate(c);
    fmi2FreeInstance(c);
    fflush(stdout);
    return 0;
}
'''


def test_a_c_master_runs_the_fmu_with_libpython_preloaded(built, tmp_path):
    import shutil
    import sysconfig
    cc = shutil.which("cc") or shutil.which("gcc")
    lib = Path(sysconfig.get_config_var("LIBDIR") or "") / (sysconfig.get_config_var("LDLIBRARY") or "")
    if cc is None or not sysconfig.get_config_var("Py_ENABLE_SHARED") or not lib.is_file():
        pytest.skip("needs a C compiler and a shared libpython")
    fmu, _ = built
    src = tmp_path / "host.c"
    src.write_text(C_HOST)
    headers = Path(fmpy.__file__).parent / "c-code"
    subprocess.run([cc, "-O1", f"-I{headers}", "-o", str(tmp_path / "host"), str(src), "-ldl"],
                   check=True, timeout=120)
    unz = tmp_path / "fmu"
    zipfile.ZipFile(fmu).extractall(unz)
    root = ET.parse(unz / "modelDescription.xml").getroot()
    vr = {sv.get("name"): sv.get("valueReference") for sv in root.iter("ScalarVariable")}
    args = [str(tmp_path / "host"), str(unz / "binaries" / "linux64" / "AAxis.so"),
            (unz / "resources").as_uri(), root.get("guid"), vr["tau_m"], vr["theta"], "30",
            "50", "0.01"]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    alone = subprocess.run(args, capture_output=True, text=True, env=env, timeout=120)
    # dlopen refused (the host's exit 2): the FMU's library has no libpython of its own
    assert alone.returncode == 2 and "undefined symbol" in alone.stderr
    env.update(LD_PRELOAD=str(lib), PYTHONPATH=os.pathsep.join(
        p for p in sys.path if p.endswith("site-packages")))
    r = subprocess.run(args, capture_output=True, text=True, env=env, timeout=120)
    rows = [line.split() for line in r.stdout.splitlines()]
    assert len(rows) == 50, r.stderr
    ref = fmpy.simulate_fmu(str(fmu), stop_time=0.5, output_interval=0.01,
                            input=steps([(0.0, 30.0)], "tau_m", 0.5), output=["theta"])
    assert [float(th) for _, th in rows] == ref["theta"][1:].tolist()
    # (the process then aborts in its exit handlers, r.returncode -6: pythonfmu's fault at
    # exit, docs/fmu.md)


def test_a_cutting_torque_from_outside_on_an_unbounded_twin():
    sc = {"name": "cut", "sim": {"duration": 0.3, "x0": [0.2, 0.0]},
          "sensors": {"velocity": "ideal"}}
    a, b = Twin(sc), Twin({**sc, "sim": {**sc["sim"], "duration": math.inf}})
    oa, ob = a.reset(), b.reset()
    while not a.done:
        c = 30.0 if oa.t < 0.15 - 1e-12 else -20.0
        oa, ob = a.step(10.0, c), b.step(10.0, c)
        assert (oa.theta, oa.theta_dot) == (ob.theta, ob.theta_dot)
    assert abs(oa.theta - 0.2) > 1e-3


def test_importing_twin_does_not_import_the_fmi_packages():
    code = ("import sys, twin, twin.cli, twin.core.runner, twin.core.twin; "
            "print(any(m in sys.modules for m in ('pythonfmu', 'fmpy')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env=ENV)
    assert r.stdout.strip() == "False", r.stderr


# -- the FMI 2.0 state machine, through fmpy's low-level FMU2Slave -----------------------------
_LOG: list = []          # (instance name, status, message) of every FMU instance here
_CALLBACKS = []


def _callbacks():
    """One set of callbacks for all instances (fmpy's logger proxy, which formats the
    message's arguments, is one per process): messages are told apart by instance name."""
    if not _CALLBACKS:
        from ctypes import byref
        from fmpy import calloc, free
        from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
        from fmpy.logging import addLoggerProxy
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg:
                                           _LOG.append((name.decode(), status, msg.decode())))
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(byref(cb))
        _CALLBACKS.append(cb)
    return _CALLBACKS[0]


class Slave:
    """An instance of the FMU driven call by call, its log messages kept as (status, text)."""

    def __init__(self, fmu, where):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave
        md = read_model_description(str(fmu))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.name = where.name
        self.s = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu), str(where)),
                           modelIdentifier=md.coSimulation.modelIdentifier, instanceName=self.name)
        self.s.instantiate(callbacks=_callbacks(), loggingOn=True)

    @property
    def log(self):
        return [(s, m) for n, s, m in _LOG if n == self.name]

    def call(self, name, *args):
        """The status of one call (0 ok, 2 discard, 3 error, 4 fatal) and the log it wrote."""
        from fmpy.fmi1 import FMICallException
        n = len(self.log)
        try:
            getattr(self.s, name)(*args)
            status = 0
        except FMICallException as e:
            status = int(str(e).split("status ")[1].split()[0])
        return status, [m for _, m in self.log[n:]], [s for s, _ in self.log[n:]]

    def start(self, stop=None, start=0.0):
        assert self.call("setupExperiment", None, start, stop)[0] == 0
        assert self.call("enterInitializationMode")[0] == 0
        assert self.call("exitInitializationMode")[0] == 0

    def real(self, name):
        return self.s.getReal([self.vr[name]])[0]

    def steps(self, n, h=0.01, t0=0.0, tau=20.0):
        out = []
        for k in range(n):
            self.s.setReal([self.vr["tau_m"]], [tau])
            assert self.call("doStep", t0 + k * h, h)[0] == 0
            out.append(self.real("theta"))
        return out

    def close(self):
        self.call("terminate")
        self.s.freeInstance()


@pytest.fixture
def slave(built, tmp_path):
    made = []

    def make():
        made.append(Slave(built[0], tmp_path / f"unzip{len(made)}"))
        return made[-1]
    yield make
    for s in made:
        s.close()


def reference_theta(slave, n, **kw):
    s = slave()
    s.start(stop=n * 0.01)
    return s.steps(n, **kw)


def test_an_infinite_stop_time_runs_until_stopped_and_terminates(slave):
    s = slave()
    status, log, _ = s.call("setupExperiment", None, 0.0, math.inf)
    assert status == 0 and log == []
    assert s.call("enterInitializationMode")[0] == 0 and s.call("exitInitializationMode")[0] == 0
    # past the scenario's duration (1.2 s) and the twin's window of 2000 physics steps (10 s)
    theta = s.steps(1100)
    assert theta[:50] == reference_theta(slave, 50)
    assert s.real("theta") == theta[-1] and math.isfinite(theta[-1])
    assert s.call("terminate")[0] == 0


def test_a_fixed_parameter_set_after_initialization_is_refused_and_changes_nothing(slave):
    ref = reference_theta(slave, 40)
    s = slave()
    s.start(stop=0.4)
    first = s.steps(20)
    status, log, levels = s.call("setReal", [s.vr["plant.mu"]], [0.3])
    # pythonfmu 0.7 returns fmi2OK from setReal (see docs/fmu.md); the refusal is in the log
    assert status == 0 and levels == [3] and "plant.mu is a fixed parameter" in log[0]
    assert s.real("plant.mu") == 0.15
    assert first + s.steps(20, t0=0.2) == ref            # the run is the run without the set
    # before exitInitializationMode it is taken
    p = slave()
    assert p.call("setupExperiment", None, 0.0, 0.4)[0] == 0
    assert p.call("setReal", [p.vr["plant.mu"]], [0.3])[1] == []
    assert p.call("enterInitializationMode")[0] == 0 and p.call("exitInitializationMode")[0] == 0
    assert p.real("plant.mu") == 0.3 and p.steps(40) != ref


def test_setting_an_output_is_refused_and_changes_nothing(slave):
    s = slave()
    s.start(stop=0.4)
    s.steps(5)
    before = s.real("theta")
    status, log, levels = s.call("setReal", [s.vr["theta"]], [3.0])
    assert status == 0 and levels == [3] and "theta is an output" in log[0]
    assert s.real("theta") == before
    status, log, levels = s.call("setReal", [99999], [1.0])         # no such variable
    assert levels == [3] and "value reference 99999" in log[0]
    assert s.steps(5, t0=0.05) == reference_theta(slave, 10)[5:]


@pytest.mark.parametrize("h, why", [(math.nan, "not a finite number"), (-0.01, "not a finite"),
                                    (math.inf, "not a finite"), (0.0075, "whole number")])
def test_a_step_of_a_bad_size_is_discarded_with_its_reason_and_the_run_goes_on(slave, h, why):
    s = slave()
    s.start(stop=0.4)
    s.steps(3)
    status, log, levels = s.call("doStep", 0.03, h)
    assert status == 2 and levels == [2] and why in log[0]
    assert s.steps(7, t0=0.03) == reference_theta(slave, 10)[3:]


def test_a_step_past_the_stop_time_or_off_the_slaves_time_is_discarded(slave):
    s = slave()
    s.start(stop=0.1)
    s.steps(8)
    status, log, _ = s.call("doStep", 0.08, 0.03)
    assert status == 2 and "past the stop time (0.1 s)" in log[0]
    status, log, _ = s.call("doStep", 0.09, 0.01)
    assert status == 2 and "not the slave's time 0.08" in log[0]
    assert s.steps(2, t0=0.08) and s.call("doStep", 0.1, 0.01)[0] == 2


def test_a_stop_time_before_the_start_time_is_refused_and_no_step_is_taken(slave):
    s = slave()
    status, log, levels = s.call("setupExperiment", None, 1.0, 0.5)
    assert status == 0 and levels == [3] and "stopTime 0.5 s is not after startTime 1.0 s" in log[0]
    s.call("enterInitializationMode")
    s.call("exitInitializationMode")
    status, log, _ = s.call("doStep", 1.0, 0.01)
    assert status == 2 and "error state (fmi2SetupExperiment: stopTime 0.5" in log[0]


def test_a_step_before_initialization_or_after_reset_is_discarded(slave):
    s = slave()
    status, log, _ = s.call("doStep", 0.0, 0.01)
    assert status == 2 and "in state instantiated" in log[0]
    s.start(stop=0.4)
    s.steps(3)
    assert s.call("reset")[0] == 0
    status, log, _ = s.call("doStep", 0.03, 0.01)
    assert status == 2 and "in state instantiated" in log[0]
    status, log, _ = s.call("doStep", 0.0, 0.01)
    assert status == 2
    # initialised again, it runs from the start
    s.start(stop=0.4)
    assert s.steps(10) == reference_theta(slave, 10)
    s.call("terminate")
    status, log, _ = s.call("doStep", 0.1, 0.01)
    assert status == 2 and "after fmi2Terminate" in log[0], (status, log)


def test_a_parameter_the_twin_refuses_is_an_error_state_not_a_crash(slave):
    s = slave()
    assert s.call("setupExperiment", None, 0.0, 0.4)[0] == 0
    assert s.call("setReal", [s.vr["plant.mu"]], [-1.0])[0] == 0
    s.call("enterInitializationMode")
    status, log, levels = s.call("exitInitializationMode")
    assert status == 0 and 3 in levels and any("plant.mu" in m for m in log)
    status, log, _ = s.call("doStep", 0.0, 0.01)
    assert status == 2 and "cannot be built" in log[0]


# -- the documented host: a Python with numpy and mujoco only ----------------------------------
HOST_PACKAGES = ["numpy", "mujoco"]    # docs/fmu.md (mujoco 4.x); fmpy only drives the FMU here


def _closure(names) -> dict:
    """The installed distributions ``names`` need at run time (extras left out)."""
    import importlib.metadata as md
    seen, todo = {}, list(names)
    while todo:
        name = todo.pop()
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in seen:
            continue
        try:
            dist = md.distribution(name)
        except md.PackageNotFoundError:      # a requirement for another platform
            continue
        seen[key] = dist
        for req in dist.requires or ():
            if ";" in req and "extra" in req.split(";", 1)[1]:
                continue
            todo.append(re.match(r"[A-Za-z0-9_.\-]+", req).group(0))
    return seen


@pytest.fixture(scope="module")
def minimal_python(tmp_path_factory):
    """A fresh virtual environment holding exactly the documented host packages and fmpy
    (with what they need), each linked from this environment's installed copy: the same
    files pip would put there, in a second instead of minutes of unpacking."""
    venv = tmp_path_factory.mktemp("host") / "venv"
    r = subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)],
                       capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        pytest.skip(f"cannot create a virtual environment: {r.stderr.strip()[-200:]}")
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                                "['purelib'])"], capture_output=True, text=True,
                               timeout=60).stdout.strip())
    for dist in _closure([*HOST_PACKAGES, "fmpy"]).values():
        tops = {Path(str(f)).parts[0] for f in dist.files or ()}
        for top in tops:
            src = Path(dist.locate_file(top))
            if src.exists() and not (site / top).exists() and not top.startswith(".."):
                (site / top).symlink_to(src)
    return py


def test_the_fmu_runs_in_a_python_with_only_numpy_and_mujoco(built, minimal_python, tmp_path):
    fmu, _ = built
    code = ("import sys, fmpy, numpy as np\n"
            "inp = np.array([(0.0, 30.0), (0.5, 30.0)], dtype=[('time', 'f8'), ('tau_m', 'f8')])\n"
            f"r = fmpy.simulate_fmu({str(fmu)!r}, stop_time=0.5, output_interval=0.01, input=inp,"
            " output=['theta'])\n"
            "print(repr(float(r['theta'][-1])), sys.modules['twin'].__file__)\n"
            "print(sorted(m for m in ('tomli_w', 'scipy', 'dask', 'rerun', 'matplotlib', "
            "'gymnasium') if m in sys.modules))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    r = subprocess.run([str(minimal_python), "-c", code], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    first, second = r.stdout.strip().splitlines()[-2:]
    theta, where = first.split()
    assert Path(where).parts[-3:] == ("resources", "twin", "__init__.py")
    assert second == "[]"                       # none of the twin's other dependencies
    ref = simulate({**load_scenario(SYSID).to_dict(), "controller": {
        "kind": "open_loop", "torque": [[0.0, 30.0]]}, "sim": {"duration": 0.5}})
    assert float(theta) == ref.theta[-1]
    # and the environment lacks them (not merely unimported)
    missing = subprocess.run([str(minimal_python), "-c", "import tomli_w"], capture_output=True,
                             text=True, env=env, timeout=60)
    assert missing.returncode == 1 and "No module named 'tomli_w'" in missing.stderr


def test_a_host_without_mujoco_is_told_so_in_the_fmus_log(built, minimal_python, tmp_path):
    fmu, _ = built
    code = ("import sys\n"
            "sys.modules['mujoco'] = None      # the host lacks it\n"
            "import fmpy, numpy as np\n"
            "log = []\n"
            "r = fmpy.simulate_fmu(%r, stop_time=0.1, output_interval=0.01, debug_logging=True,"
            " logger=lambda c, n, s, cat, m: log.append((s, m.decode())))\n"
            "print(r['time'][-1]); print([m for s, m in log if s == 3][0])\n") % str(fmu)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    r = subprocess.run([str(minimal_python), "-c", code], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    last_time, message = r.stdout.strip().splitlines()[-2:]
    assert float(last_time) == 0.0                      # no step taken (fmi2Discard)
    assert message.startswith("the FMU needs numpy and mujoco 4.x in the Python that runs it")
    assert str(minimal_python.parent) in message and "mujoco" in message.split(": ", 1)[1]


def test_fmu_builds_a_scenario_whose_metrics_window_a_shorter_run_would_empty(tmp_path):
    # step_pid's metrics.settle_time is 2 s: a 2 s run leaves no error window, but an FMU
    # computes no metrics
    out = tmp_path / "pid.fmu"
    r = cli("fmu", str(ROOT / "scenarios" / "paper" / "step_pid.toml"), "--with-controller",
            "--set", "sim.duration=2", "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert validate_fmu(str(out)) == []
    run = cli("run", str(ROOT / "scenarios" / "paper" / "step_pid.toml"), "--set",
              "sim.duration=2", "--out", str(tmp_path / "run"))
    assert run.returncode == 2 and "metrics.settle_time" in run.stderr   # a run does
