"""``a-axis tune``: search a scenario's controller parameters with optuna's TPE, the trials run
in parallel on the Dask cluster the sweeps use (optuna's ask/tell, one Dask future per run).

A trial sets the chosen ``[controller]`` parameters (as ``--set controller.NAME=value`` would)
and runs the scenario, or, with ``--robust SWEEP.toml``, the scenario on each of the sweep's
perturbed plants (its ``[vary]`` values but the controller's). Its objectives are the error
(max |e| on t >= settle_time; with --robust the p95 of it over the plants) and the chattering
(its median over the plants), both minimized: a Pareto front, or one weighted objective
``log10(error / 1 rad) + weight * log10(chattering / 1 Nm/s)``. The study lives in
``DIR/study.db`` (optuna's RDB storage on SQLite; the search's journal, written as trials are
told): an interrupted search keeps its trials and ``--resume`` goes on. What is searched and a
trial's score are twin/studies/tune_setup.py. The outputs (best.toml, trials.csv, pareto.png,
report.md) are one set (twin.outputs.output_set), written by twin/studies/tune_report.py when
the search is done; a new search (not --resume) removes the old set at its start. optuna is
an optional extra (``[tune]``), imported only here and only when a search runs.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from twin import checks
from twin.errors import ScenarioError
from twin.stop import stopping
from twin.studies.tune_report import evaluated, is_evaluated
from twin.studies.tune_setup import (CHATTER_FLOOR, OBJECTIVES, Range, Setup,  # noqa: F401
                                     parse_range, plant_raw, score, setup, weighted)

STUDY_NAME = "a-axis-tune"
STUDY_FILE = "study.db"


# -- the sweep functions tuning uses: one place, since twin/studies/sweep.py may move -------------------
def sweep_api():
    """(load_sweep, dask_client, run_one) of the sweeps (their public functions)."""
    from twin.studies.sweep_dask import dask_client, run_one
    from twin.studies.sweep_file import load_sweep
    return load_sweep, dask_client, run_one


# -- the search ---------------------------------------------------------------------------------
def _optuna():
    try:
        import optuna
    except ImportError:
        raise ScenarioError("tune", "optuna is not installed (pip install 'a-axis-twin[tune]')"
                            ) from None
    return optuna


def _sampler(optuna, seed: int, done: int):
    # a resumed search must not replay the first run's random start-up points: the seed of the
    # sampler depends on the trials already done (a fresh search uses --seed itself)
    s = seed if done == 0 else int(np.random.SeedSequence([seed, done]).generate_state(1)[0])
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(seed=s, multivariate=True, constant_liar=True)


def open_study(su: Setup, out: Path, resume: bool):
    """The study in ``out/study.db``: new (an old one is replaced) or, with ``resume``, the old
    one if it is this search (ScenarioError else). Returns (optuna, study)."""
    optuna = _optuna()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    db = out / STUDY_FILE
    if resume and not db.exists():
        raise ScenarioError("--resume", f"{db} does not exist: nothing to resume", su.source)
    out.mkdir(parents=True, exist_ok=True)
    if not resume and db.exists():
        print(f"note: replacing {db} (use --resume to continue it)", file=sys.stderr)
        db.unlink()
    storage = optuna.storages.RDBStorage(f"sqlite:///{db.resolve()}")
    if resume:
        try:
            study = optuna.load_study(study_name=STUDY_NAME, storage=storage)
        except KeyError:
            raise ScenarioError("--resume", f"{db} holds no a-axis tune study", su.source) from None
        if study.user_attrs.get("digest") != su.digest:
            raise ScenarioError("--resume", f"{db} is another search (scenario, parameters, "
                                "ranges, objective, seed or --robust differ); rerun without "
                                "--resume to start over", su.source)
    else:
        directions = ["minimize"] * (2 if su.objective == "pareto" else 1)
        study = optuna.create_study(study_name=STUDY_NAME, storage=storage, directions=directions)
        study.set_user_attr("digest", su.digest)
        study.set_user_attr("params", list(su.params))
        # the first trial is the scenario's own parameters (when the ranges hold them): the
        # search starts from the known point, and its best is never worse than it
        if all(r.low <= su.baseline[r.name] <= r.high for r in su.ranges):
            study.enqueue_trial(dict(su.baseline))
    done = n_done(study)
    study.sampler = _sampler(optuna, su.seed, done)
    _requeue_unfinished(optuna, study)
    return optuna, study


def n_done(study) -> int:
    """Trials evaluated (complete, or failed by their runs), not those interrupted."""
    return len(evaluated(study))


def _requeue_unfinished(optuna, study) -> None:
    """Trials left running by a killed search: marked failed, their points queued again."""
    running = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))
    for t in running:
        if not is_evaluated(study.tell(t.number, state=optuna.trial.TrialState.FAIL,
                                       skip_if_finished=True)):
            study.enqueue_trial(dict(t.params))


def distributions(optuna, su: Setup) -> dict:
    return {r.name: optuna.distributions.FloatDistribution(r.low, r.high, log=r.log)
            for r in su.ranges}


class Progress:
    """Trials done, best so far, ETA on stderr: in place on a terminal, every ~10 % else."""

    def __init__(self, total: int, done: int, stream=None):
        self.total, self.done0, self.done = total, done, done
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._decile = 10 * done // max(total, 1) + 1
        self._open = False

    def update(self, best: str) -> None:
        self.done += 1
        el = time.perf_counter() - self.t0
        new = self.done - self.done0
        eta = f"{(self.total - self.done) * el / new:.0f} s" if new else "?"
        text = (f"tune: {self.done}/{self.total} trials ({100 * self.done / self.total:.0f} %), "
                f"{best}, {el:.1f} s elapsed, ETA {eta}")
        if self.tty:
            self.stream.write("\r" + text + "\x1b[K")
            self._open = True
        elif 10 * self.done >= self._decile * self.total:
            self._decile = 10 * self.done // self.total + 1
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False


def _tell(optuna, study, su: Setup, trial, sc: dict) -> None:
    # "status" last: a trial that has it has all its numbers (see tune_report.evaluated)
    for k, v in sc.items():
        if k != "status":
            trial.set_user_attr(k, v)
    trial.set_user_attr("status", sc["status"])
    if sc["status"] != "ok":
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
    elif su.objective == "pareto":
        # in decades: errors span several, and the sampler's weights should not favour the
        # large-error end of the front
        study.tell(trial, [math.log10(sc["error"]) if sc["error"] > 0 else -300.0,
                           math.log10(max(sc["chattering"], CHATTER_FLOOR))])
    else:
        study.tell(trial, weighted(sc["error"], sc["chattering"], su.weight))


def _best_text(study) -> str:
    errs = [(t.user_attrs["error"], t.user_attrs["chattering"])
            for t in evaluated(study) if t.user_attrs["status"] == "ok"]
    if not errs:
        return "no trial ok yet"
    e, c = min(errs)
    return f"lowest error {e:.3g} rad (chattering {c:.3g} Nm/s)"


def _completed(ac, stop):
    """The futures of ``ac`` as they finish (more may be added meanwhile); with ``stop``,
    a stop request raises KeyboardInterrupt within twin.stop.POLL_S, between two tells."""
    from twin.stop import POLL_S
    while not ac.is_empty():
        if stop is not None:
            while not ac.has_ready():
                if stop.wait(POLL_S):
                    raise KeyboardInterrupt
        yield next(ac)


def search(su: Setup, study, optuna, client, n_parallel: int, run_one, progress=None,
           stop=None) -> int:
    """Run trials until the study has ``su.trials`` evaluated ones; returns how many ran now.

    At most ``n_parallel`` trials are in flight (one: the order, hence the result, depends on
    --seed alone). Each trial's runs are Dask futures; it is told when its last run is back.
    On KeyboardInterrupt (or ``stop``, a twin.stop.Stop, requested) the trials in flight are
    marked failed and their points queued again (so --resume evaluates them), then the
    interrupt goes on as KeyboardInterrupt.
    """
    from distributed import as_completed
    dists = distributions(optuna, su)
    todo = su.trials - n_done(study)
    if todo <= 0:
        return 0
    prog = progress or Progress(su.trials, su.trials - todo)
    inflight: dict[int, dict] = {}     # trial number -> {trial, mets, left}
    owner: dict = {}                   # future -> (trial number, run index)
    ac = as_completed()
    asked = told = 0

    def ask_more():
        nonlocal asked
        while len(inflight) < n_parallel and asked < todo:
            trial = study.ask(dists)
            asked += 1
            params = {r.name: trial.params[r.name] for r in su.ranges}
            raws = [plant_raw(su.raw, params, v) for v in su.plants] if su.plants \
                else [plant_raw(su.raw, params)]
            inflight[trial.number] = {"trial": trial, "mets": [None] * len(raws),
                                      "left": len(raws)}
            for i, raw in enumerate(raws):
                fut = client.submit(run_one, raw, pure=False,
                                    key=f"a-axis-tune-{trial.number}-{i}-{time.time_ns()}")
                owner[fut] = (trial.number, i)
                ac.add(fut)

    try:
        ask_more()
        for fut in _completed(ac, stop):
            num, i = owner.pop(fut)
            try:
                met = fut.result()
            except Exception as e:    # the worker died: that run failed, the search goes on
                met = {"status": "error", "error": f"{type(e).__name__}: {e}"}
            fut.release()
            slot = inflight[num]
            slot["mets"][i] = met
            slot["left"] -= 1
            if slot["left"] == 0:
                _tell(optuna, study, su, slot["trial"], score(slot["mets"], bool(su.plants)))
                del inflight[num]
                told += 1
                prog.update(_best_text(study))
                ask_more()
    except KeyboardInterrupt:
        for slot in inflight.values():
            t = slot["trial"]
            if not is_evaluated(study.tell(t, state=optuna.trial.TrialState.FAIL,
                                           skip_if_finished=True)):
                study.enqueue_trial(dict(t.params))
        for fut in owner:
            fut.cancel()
        raise
    finally:
        prog.close()
    return told


def evaluate(client, run_one, su: Setup, params: dict) -> dict:
    """``params`` on the scenario and (with --robust) on the perturbed plants: the nominal
    score under "nominal", the robust one under "robust"."""
    raws = {"nominal": [plant_raw(su.raw, params)]}
    if su.plants:
        raws["robust"] = [plant_raw(su.raw, params, v) for v in su.plants]
    stamp = time.time_ns()
    futs = {k: client.map(run_one, v, pure=False,
                          key=[f"a-axis-tune-eval-{k}-{i}-{stamp}" for i in range(len(v))])
            for k, v in raws.items()}
    return {k: score(client.gather(f), k == "robust") for k, f in futs.items()}


def _storage_error(e: BaseException) -> bool:
    """An error of the study's database (SQLite under a full disk or ``ulimit -f``, a file
    that is not a database): optuna's, or SQLAlchemy's it lets through."""
    from optuna.exceptions import StorageInternalError
    return isinstance(e, StorageInternalError) or type(e).__module__.startswith("sqlalchemy")


def _interrupted(e: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in the chain of ``e``."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def _check_study_file(db: Path, source: str) -> None:
    """--resume: ``db`` must be an SQLite database (optuna would fail deep inside SQLAlchemy)."""
    if not db.exists():
        raise ScenarioError("--resume", f"{db} does not exist: nothing to resume", source)
    checks.input_file(db, "--resume", source)
    with open(db, "rb") as f:
        head = f.read(16)
    if head and head != b"SQLite format 3\x00":
        raise ScenarioError("--resume", f"{db} is not an SQLite database (not a study of "
                            "a-axis tune)", source)


def main(args) -> int:
    """The ``a-axis tune`` command (twin/cli.py parses the arguments)."""
    from twin.outputs.output_set import OutputSet
    from twin.outputs.report import EXIT_INTERRUPTED, EXIT_WRITE, one_line
    from twin.studies import tune_report
    su = setup(args.scenario, args.params, sets=args.set, ranges=args.range, robust=args.robust,
               draws=args.draws, objective=args.objective, weight=args.weight, seed=args.seed,
               trials=args.trials, max_chattering=args.max_chattering)
    checks.workers(args.workers, "--workers", su.source)
    checks.nonempty(args.scheduler, "--scheduler", su.source)
    out = checks.out_dir(args.out, Path("runs") / "tune" / su.name,
                         (STUDY_FILE, *tune_report.OUTPUTS), "--out", su.source)
    _optuna()                                   # missing: bad input, before anything runs
    if args.resume:
        _check_study_file(out / STUDY_FILE, su.source)
    _, dask_client, run_one = sweep_api()
    t0 = time.perf_counter()
    study = None
    try:
        # the cluster first: a --scheduler that cannot be reached leaves no study behind
        with dask_client(args.scheduler, args.workers, su.source) as client:
            optuna, study = open_study(su, out, args.resume)
            if not args.resume:     # the old outputs describe the study just replaced
                OutputSet(out, tune_report.OUTPUTS).retire(tune_report.OUTPUTS)
            n_parallel = args.workers or max(1, sum(client.nthreads().values()))
            baseline = evaluate(client, run_one, su, su.baseline)
            with stopping() as stop:      # a stop between two tells, not inside a commit
                ran = search(su, study, optuna, client, n_parallel, run_one, stop=stop)
            best = tune_report.pick(study, su)
            best_eval = evaluate(client, run_one, su, best.params) if best is not None else None
    except KeyboardInterrupt:
        kept = n_done(study) if study is not None else 0
        print(f"tune interrupted: {kept} of {su.trials} trials kept in {out / STUDY_FILE}; "
              "rerun with --resume to go on", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:
        if not _storage_error(e):
            raise
        if _interrupted(e):       # the signal came inside a database write (rolled back)
            print(f"tune interrupted: the trials told are kept in {out / STUDY_FILE}; rerun "
                  "with --resume to go on", file=sys.stderr)
            return EXIT_INTERRUPTED
        print(f"error: {out / STUDY_FILE}: cannot write the study ({one_line(e)[:300]}); the "
              "trials told before are kept (--resume goes on)", file=sys.stderr)
        return EXIT_WRITE
    wall = time.perf_counter() - t0
    try:
        tune_report.write_all(out, su, study, best, baseline, best_eval,
                              {"wall_time_s": wall, "ran": ran, "workers": n_parallel})
    except OSError as e:    # a full disk, say: the study is kept, the outputs can be redone
        where = one_line(e.filename or out)
        print(f"error: {where}: cannot write ({one_line(e.strerror or e)}); the trials are "
              f"kept in {out / STUDY_FILE} (--resume writes the outputs again)", file=sys.stderr)
        return EXIT_WRITE
    print(tune_report.summary_line(su, study, best, baseline, best_eval, out))
    return 0
