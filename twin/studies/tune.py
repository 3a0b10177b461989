"""``a-axis tune``: search a scenario's controller parameters with optuna's TPE, the trials run
in parallel on the Dask cluster the sweeps use (optuna's ask/tell, one Dask future per run).

A trial sets the chosen ``[controller]`` parameters (as ``--set controller.NAME=value`` would)
and runs the scenario, or, with ``--robust SWEEP.toml``, the scenario on each of the sweep's
perturbed plants (its ``[vary]`` values but the controller's). Its objectives are the error
(max |e| on t >= settle_time; with --robust the p95 of it over the plants) and the chattering
(its median over the plants), both minimized: a Pareto front, or one weighted objective
``log10(error / 1 rad) + weight * log10(chattering / 1 Nm/s)``. The study lives in
``DIR/study.db`` (optuna's RDB storage on SQLite): an interrupted search keeps its trials and
``--resume`` goes on. The outputs (best.toml, trials.csv, pareto.png, report.md) are written by
twin/studies/tune_report.py. optuna is an optional extra (``[tune]``), imported only here and only when
a search runs.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twin.errors import ScenarioError
from twin.core.scenario import apply_override, from_dict, parse_value, read_toml
from twin.studies.tune_report import evaluated, is_evaluated

OBJECTIVES = ("pareto", "weighted")
STUDY_NAME = "a-axis-tune"
STUDY_FILE = "study.db"
FORMAT = 1            # of the study's identity (part of its hash)
CHATTER_FLOOR = 1e-9  # Nm/s: a constant torque has chattering 0, whose log10 is -inf


# -- the sweep functions tuning uses: one place, since twin/studies/sweep.py may move -------------------
def _sweep_api():
    """(load_sweep, dask_client, run_one) of the sweeps (their public functions)."""
    from twin.studies.sweep_dask import dask_client, run_one
    from twin.studies.sweep_file import load_sweep
    return load_sweep, dask_client, run_one


# -- what to search -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Range:
    """The search range of one parameter (its unit is the parameter's)."""
    name: str
    low: float
    high: float
    log: bool
    source: str          # "declared", "derived" (decades around the default) or "--range"

    def text(self) -> str:
        return f"{self.low:g} to {self.high:g}" + (" (log)" if self.log else " (linear)")


@dataclass
class Setup:
    """Everything a search needs, checked before anything runs or is written."""
    source: str                        # the scenario file
    raw: dict                          # the scenario as parsed, --set applied
    name: str                          # the scenario's name
    kind: str                          # the controller kind
    ranges: tuple[Range, ...]
    baseline: dict                     # the scenario's own values of the tuned parameters
    docs: dict                         # parameter name -> its declaration's doc (with unit)
    objective: str = "pareto"
    weight: float = 0.1
    seed: int = 0
    trials: int = 60
    robust: str | None = None          # the sweep file
    plants: tuple[dict, ...] = ()      # with --robust: the [vary] values of each plant
    robust_keys: tuple[str, ...] = ()
    max_chattering: float | None = None
    digest: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def params(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.ranges)

    @property
    def n_runs(self) -> int:
        """Runs per trial."""
        return len(self.plants) or 1


def parse_range(text: str, source: str) -> tuple[str, float, float, bool]:
    """``NAME=lo:hi[:log|:lin]`` -> (name, lo, hi, log); ScenarioError on bad input."""
    def bad(why):
        return ScenarioError("--range", f"{text!r}: {why} (expected NAME=lo:hi[:log])", source)
    name, eq, spec = text.partition("=")
    name = name.strip()
    if not eq or not name:
        raise bad("no NAME=")
    parts = [p.strip() for p in spec.split(":")]
    if len(parts) not in (2, 3):
        raise bad("expected two bounds")
    scale = parts[2] if len(parts) == 3 else None
    if scale not in (None, "log", "lin"):
        raise bad(f"unknown scale {scale!r} (log or lin)")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise bad("the bounds must be numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise bad("the bounds must be finite")
    if not lo < hi:
        raise bad(f"low must be < high, got {lo:g} >= {hi:g}")
    log = scale == "log"
    if log and lo <= 0:
        raise bad(f"a log range needs low > 0, got {lo:g}")
    return name, lo, hi, log


def _declarations(raw: dict, source: str):
    """The controller's parameter declarations (controllers.base.Param) and the built
    controller's parameters, from the scenario as the runner builds it."""
    from twin.core.runner import prepare
    prep = prepare(from_dict(copy.deepcopy(raw), source))
    decl = getattr(prep.controller, "PARAMS", None)
    if not decl:
        raise ScenarioError("--params", f"controller {prep.scenario.controller.kind!r} declares "
                            "no parameters to tune", source)
    return prep.scenario, {p.name: p for p in decl}, prep.controller_params


def setup(path: str, params: str, *, sets=(), ranges=(), robust=None, draws=None,
          objective="pareto", weight=0.1, seed=0, trials=60, max_chattering=None) -> Setup:
    """Check a tune command's input; ScenarioError (one line, exit 2) on anything wrong."""
    from controllers.base import search_range
    src = str(path)
    raw = read_toml(path)
    for item in sets:
        k, eq, v = item.partition("=")
        if not eq or not k.strip():
            raise ScenarioError("--set", f"expected SECTION.KEY=VALUE, got {item!r}", src)
        try:
            apply_override(raw, k.strip(), parse_value(v.strip()))
        except ScenarioError as e:
            raise e.in_file(src) from None
    sc, decl, built = _declarations(raw, src)

    def bad(where, why):
        return ScenarioError(where, why, src)

    if objective not in OBJECTIVES:
        raise bad("--objective", f"unknown objective {objective!r} "
                  f"(known: {', '.join(OBJECTIVES)})")
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise bad("--trials", f"must be an integer >= 1, got {trials!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise bad("--seed", f"must be an integer >= 0, got {seed!r}")
    if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight >= 0):
        raise bad("--weight", f"must be a finite number >= 0, got {weight!r}")
    if max_chattering is not None and not (math.isfinite(max_chattering) and max_chattering > 0):
        raise bad("--max-chattering", f"must be a finite number > 0 Nm/s, got {max_chattering!r}")

    names = [n.strip() for n in str(params).split(",")]
    if not params or not all(names):
        raise bad("--params", f"expected NAME[,NAME...], got {params!r}")
    if len(set(names)) != len(names):
        raise bad("--params", f"a parameter is named twice in {params!r}")
    known = ", ".join(sorted(decl))
    for n in names:
        if n not in decl:
            raise bad("--params", f"{n!r} is not a parameter of controller "
                      f"{sc.controller.kind!r} (known: {known})")
        if decl[n].kind != "float":
            raise bad("--params", f"{n!r} is a {decl[n].kind} parameter; only numbers are tuned")
    given = {}
    for text in ranges:
        n, lo, hi, log = parse_range(text, src)
        if n not in names:
            raise bad("--range", f"{n!r} is not among --params ({', '.join(names)})")
        if n in given:
            raise bad("--range", f"{n!r} is given twice")
        given[n] = (lo, hi, log)
    out = []
    for n in names:
        p = decl[n]
        if n in given:
            lo, hi, log = given[n]
            how = "--range"
        else:
            r = search_range(p)
            if r is None:
                raise bad("--params", f"{n!r} has no default search range (its declaration "
                          f"allows any sign or defaults to 0): give --range {n}=lo:hi")
            lo, hi, log = r
            how = "declared" if p.search is not None else "derived"
        for v in (lo, hi):
            why = p.check(v) if p.check is not None else None
            if why:
                raise bad("--range" if how == "--range" else "--params",
                          f"{n}: the bound {v:g} is not allowed ({why})")
        out.append(Range(n, lo, hi, log, how))

    su = Setup(src, raw, sc.name, sc.controller.kind, tuple(out),
               {n: float(built[n]) for n in names}, {n: decl[n].doc for n in names},
               objective, float(weight), seed, trials, max_chattering=max_chattering)
    if robust is not None:
        _robust_plants(su, robust, draws)
    elif draws is not None:
        raise bad("--draws", "only with --robust (the sweep's draws)")
    su.digest = _digest(su)
    return su


def _robust_plants(su: Setup, path: str, draws: int | None) -> None:
    """The sweep's perturbed plants: its grid points (but controller keys) times its first
    ``draws`` draws (all of them by default), each checked on the scenario."""
    load_sweep = _sweep_api()[0]
    sw = load_sweep(path)
    if draws is not None and (isinstance(draws, bool) or not isinstance(draws, int) or draws < 1):
        raise ScenarioError("--draws", f"must be an integer >= 1, got {draws!r}", su.source)
    keys = tuple(k for k in sw.keys if not k.startswith("controller."))
    if not keys:
        raise ScenarioError("--robust", f"{path}: the sweep varies only the controller: "
                            "no perturbed plants", su.source)
    grid = [k for k in keys if k in sw.grid]
    n = min(draws or sw.runs, sw.runs)
    plants = []
    for combo in itertools.product(*(sw.grid[k] for k in grid)):
        point = dict(zip(grid, combo))
        for i in range(n):
            d = sw.draws(i)
            plants.append({k: point[k] if k in point else d[k] for k in keys})
    for j, values in enumerate(plants[:1] + plants[-1:]):   # a wrong key is bad input now
        try:
            from_dict(plant_raw(su.raw, su.baseline, values), su.source)
        except ScenarioError as e:
            raise ScenarioError("--robust", f"{path}: {e.where}: {e.why}", su.source) from None
    su.robust, su.plants, su.robust_keys = str(path), tuple(plants), keys
    su.extra["sweep_digest"] = sw.digest
    su.extra["sweep_runs"] = sw.runs


def plant_raw(raw: dict, params: dict, values: dict | None = None) -> dict:
    """The scenario with the controller parameters ``params`` and the [vary] ``values``."""
    out = copy.deepcopy(raw)
    for k, v in params.items():
        apply_override(out, f"controller.{k}", float(v))
    for k, v in (values or {}).items():
        apply_override(out, k, v)
    return out


def _digest(su: Setup) -> str:
    ident = {"format": FORMAT, "scenario": su.raw, "ranges": [r.__dict__ for r in su.ranges],
             "objective": su.objective, "weight": su.weight if su.objective == "weighted" else None,
             "seed": su.seed, "robust": su.extra.get("sweep_digest"), "plants": su.plants}
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()


# -- one trial's score --------------------------------------------------------------------------
def score(mets: list[dict], robust: bool) -> dict:
    """A trial's numbers from the metrics of its runs (one, or one per perturbed plant).

    ``error``: max |e| (rad), with ``robust`` the p95 over the runs (numpy's linear
    interpolation, as the sweep summaries); ``chattering`` (Nm/s): the run's, or the median.
    A run that failed, diverged or has no error window makes the trial fail (``status``).
    """
    bad = [m for m in mets if m.get("status") != "ok" or m.get("max_abs_error") is None
           or m.get("chattering") is None]
    if bad:
        m = bad[0]
        return {"status": m.get("status") if m.get("status") != "ok" else "error",
                "error_text": str(m.get("error") or m.get("message") or "no error window"),
                "n_failed": len(bad), "n_runs": len(mets)}
    e = np.array([m["max_abs_error"] for m in mets], dtype=float)
    c = np.array([m["chattering"] for m in mets], dtype=float)
    out = {"status": "ok", "n_runs": len(mets), "n_failed": 0,
           "error": float(np.percentile(e, 95)) if robust else float(e[0]),
           "chattering": float(np.median(c)) if robust else float(c[0])}
    if robust:
        out["median_error"] = float(np.median(e))
        out["worst_error"] = float(np.max(e))
    return out


def weighted(err: float, chat: float, weight: float) -> float:
    """The weighted objective: log10(error / 1 rad) + weight * log10(chattering / 1 Nm/s)."""
    return math.log10(err) + weight * math.log10(max(chat, CHATTER_FLOOR))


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


def search(su: Setup, study, optuna, client, n_parallel: int, run_one, progress=None) -> int:
    """Run trials until the study has ``su.trials`` evaluated ones; returns how many ran now.

    At most ``n_parallel`` trials are in flight (one: the order, hence the result, depends on
    --seed alone). Each trial's runs are Dask futures; it is told when its last run is back.
    On KeyboardInterrupt the trials in flight are marked failed and their points queued again
    (so --resume evaluates them), then the interrupt goes on.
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
        for fut in ac:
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


def main(args) -> int:
    """The ``a-axis tune`` command (twin/cli.py parses the arguments)."""
    from twin.studies import tune_report
    from twin.outputs.files import check_writable
    su = setup(args.scenario, args.params, sets=args.set, ranges=args.range, robust=args.robust,
               draws=args.draws, objective=args.objective, weight=args.weight, seed=args.seed,
               trials=args.trials, max_chattering=args.max_chattering)
    if args.workers is not None and args.workers < 1:
        raise ScenarioError("--workers", f"must be >= 1, got {args.workers}", su.source)
    out = Path(args.out) if args.out else Path("runs") / "tune" / su.name
    for name in (STUDY_FILE, *tune_report.OUTPUTS):
        check_writable(out / name, "--out", su.source)
    _optuna()                                   # missing: bad input, before anything runs
    if args.resume and not (out / STUDY_FILE).exists():
        raise ScenarioError("--resume", f"{out / STUDY_FILE} does not exist: nothing to resume",
                            su.source)
    _, dask_client, run_one = _sweep_api()
    t0 = time.perf_counter()
    # the cluster first: a --scheduler that cannot be reached leaves no study behind
    with dask_client(args.scheduler, args.workers, su.source) as client:
        optuna, study = open_study(su, out, args.resume)
        n_parallel = args.workers or max(1, sum(client.nthreads().values()))
        baseline = evaluate(client, run_one, su, su.baseline)
        try:
            ran = search(su, study, optuna, client, n_parallel, run_one)
        except KeyboardInterrupt:
            kept = n_done(study)
            print(f"tune interrupted: {kept} of {su.trials} trials kept in {out / STUDY_FILE}; "
                  "rerun with --resume to go on", file=sys.stderr)
            raise
        best = tune_report.pick(study, su)
        best_eval = evaluate(client, run_one, su, best.params) if best is not None else None
    wall = time.perf_counter() - t0
    try:
        tune_report.write_all(out, su, study, best, baseline, best_eval,
                              {"wall_time_s": wall, "ran": ran, "workers": n_parallel})
    except OSError as e:    # a full disk, say: the study is kept, the outputs can be redone
        where = " ".join(str(e.filename or out).split())
        print(f"error: {where}: cannot write ({' '.join(str(e.strerror or e).split())}); the "
              f"trials are kept in {out / STUDY_FILE} (--resume writes the outputs again)",
              file=sys.stderr)
        return 1
    print(tune_report.summary_line(su, study, best, baseline, best_eval, out))
    return 0
