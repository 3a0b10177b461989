"""The twin as a Gymnasium environment: ``import twin.faces.gym`` registers ``AAxis-v0``.

A thin layer on :class:`twin.core.twin.Twin`: an action is the motor torque held for one control
period (``Twin.step``), the observation is what the drive's controller sees at the next
control instant. Details, bounds and domain randomisation: ``docs/gym.md``.

- Action: ``Box([-L], [L], float32)``, the motor torque in Nm; L is the scenario plant's torque
  limit (±50 Nm by default), or ``torque_bound`` (default 500 Nm when the plant has none). The
  twin saturates at the plant's limit, whatever the Box says.
- Observation: float32 ``[θ_enc rad, θ̇_est rad/s, x_d rad, ẋ_d rad/s, ẍ_d rad/s²]`` (the
  encoder angle, the velocity estimate and the reference), a new array every call.
- Reward: ``−|θ − x_d|`` (rad; θ the true angle at the new control instant), minus
  ``chattering_weight · |τ_k − τ_{k−1}|`` (per Nm of change of the applied torque between two
  consecutive control periods; none on the first).
- ``truncated`` at the scenario's duration (``duration / dt_control`` steps), ``terminated``
  when the run diverges (a non-finite torque, |θ| ≥ THETA_MAX, |θ̇| ≥ OMEGA_MAX, or a MuJoCo
  warning: ``Twin.status``).
- ``reset(seed, options={"plant": {...}})`` rebuilds the *true* plant with those ``[plant]``
  overrides (the scenario's reference, sim and sensors are kept); :func:`plant_sampler` draws
  such options from a sweep file's random ``[vary]`` keys.

gymnasium is an optional dependency (``pip install a-axis-twin[gym]``); ``import twin`` does
not import it.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from pathlib import Path

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as e:   # pragma: no cover - the extra is not installed
    raise ImportError("twin.faces.gym needs gymnasium: pip install 'a-axis-twin[gym]'") from e
import numpy as np

from twin.errors import ScenarioError
from twin.core.params import PlantParams
from twin.core.scenario import as_scenario, from_dict
from twin.core.loop import ClosedLoop
from twin.core.twin import OMEGA_MAX, THETA_MAX, Twin
from twin.core.wormgear import MODE_NAMES

ENV_ID = "AAxis-v0"
UNLIMITED_TORQUE_BOUND = 500.0   # Nm: the action Box when the plant has no torque limit
REF_BOUND_MIN = 1.0              # rad, rad/s, rad/s²: the least observation bound of x_d, ẋ_d, ẍ_d
PLANT_CACHE = 8                  # compiled plants (twins) kept per env, by their parameters
OPTION_KEYS = ("plant",)


def default_scenario():
    """The scenario of ``AAxis-v0`` when none is given: the paper's sine test (x_d = 0.5 sin(πt)
    rad, 10 s, x0 = [0.5 rad, 0]); its plant, reference, sim and sensors (its [controller] is
    not used: the agent is the controller), as shipped in the package (twin.resources)."""
    from twin.resources import scenario_dir
    return scenario_dir("paper") / "sine_tsmc_sat.toml"


def _sweep_api():
    """The sweep file module's public draw API (the one place twin.faces.gym imports it)."""
    from twin.studies.sweep_file import DISTS, Dist, load_sweep
    return load_sweep, Dist, DISTS


class AAxisEnv(gym.Env):
    """The A-axis twin of ``scenario`` (a Scenario, dict or path; default the paper's sine).

    ``chattering_weight`` (rad/Nm: the reward lost per Nm of torque change between control
    periods),
    ``plant_sampler`` (a sweep file or dict for :func:`plant_sampler`, or a callable
    ``rng -> {"plant": {...}}``: every reset without ``options["plant"]`` draws the true plant
    from it with the env's seeded ``np_random``), ``torque_bound`` (Nm, the action Box; default
    the plant's torque limit), ``render_mode`` None or "ansi" (one line of text per call).
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(self, scenario=None, *, chattering_weight: float = 0.0, plant_sampler=None,
                 torque_bound: float | None = None, render_mode: str | None = None):
        sc = as_scenario(default_scenario() if scenario is None else scenario)
        if not (isinstance(chattering_weight, (int, float)) and math.isfinite(chattering_weight)
                and chattering_weight >= 0.0):
            raise ValueError(f"chattering_weight must be a finite number >= 0 (per Nm), "
                             f"got {chattering_weight!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.scenario = sc
        self.chattering_weight = float(chattering_weight)
        self.render_mode = render_mode
        self._sampler = _as_sampler(plant_sampler)
        self._base = Twin(sc)
        if self._base.unbounded:
            raise ValueError("AAxis-v0 needs a finite sim.duration (the episode's length), "
                             "got inf")
        self._twins: collections.OrderedDict = collections.OrderedDict()
        self.twin = self._base
        self.metadata = {**self.metadata, "render_fps": 1.0 / self._base.dt_control}

        self.loop = ClosedLoop(self._base)
        lim = self.loop.torque_limit
        if torque_bound is None:
            torque_bound = lim if math.isfinite(lim) else UNLIMITED_TORQUE_BOUND
        if not (isinstance(torque_bound, (int, float)) and 0.0 < torque_bound < math.inf):
            raise ValueError(f"torque_bound must be a finite number > 0 (Nm), got {torque_bound!r}")
        b = np.float32(torque_bound)
        self.action_space = spaces.Box(-b, b, shape=(1,), dtype=np.float32)
        hi = self._obs_bound()
        self.observation_space = spaces.Box(-hi, hi, dtype=np.float32)
        self._obs = None
        self._tau_prev = None
        self._tau = 0.0

    def _obs_bound(self) -> np.ndarray:
        """|θ_enc| < THETA_MAX (+ one encoder step) until the run diverges; the velocity estimate
        is a difference of two such angles over dt_control (or |θ̇| < OMEGA_MAX if ideal); each
        reference component within the larger of its extreme over the episode and 1 (rad,
        rad/s, rad/s²: a constant reference would otherwise give a degenerate Box)."""
        tw, sens = self._base, self.scenario.sensors
        th = THETA_MAX + math.radians(sens.encoder_step_deg)
        w = OMEGA_MAX if sens.velocity == "ideal" else 2.0 * th / tw.dt_control
        ref = tw.task.setpoint(np.arange(tw.n_control + 1) * tw.dt_control)
        refb = [max(float(np.max(np.abs(r))), REF_BOUND_MIN) for r in ref]
        return np.array([th, w, *refb], dtype=np.float32)

    # -- the Gymnasium interface ---------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = {} if options is None else options
        for k in options:
            if k not in OPTION_KEYS:
                raise ValueError(f"unknown reset option {k!r} (known: {', '.join(OPTION_KEYS)})")
        overrides = options.get("plant")
        if overrides is None and self._sampler is not None:
            overrides = self._sampler(self.np_random)["plant"]
        self.twin = self._twin_for(overrides or {})
        self.loop = ClosedLoop(self.twin)
        obs = self.loop.reset()
        self._obs, self._tau_prev, self._tau = obs, None, 0.0
        info = self._info(obs)
        info["plant"] = dict(overrides or {})
        # the first five fields (the motor velocity is not in the observation space)
        return np.array(obs.measurement[:5], dtype=np.float32), info

    def step(self, action):
        try:
            (tau,) = action           # the Box's shape (1,) (unpacking: a quarter of asarray)
        except TypeError:
            tau = action              # a plain number
        except ValueError:
            raise ValueError(f"the action is one motor torque (Nm), got shape "
                             f"{np.shape(action)}") from None
        loop = self.loop
        tau = float(tau)
        obs = loop.step(tau)
        self._obs = obs
        m = obs.measurement
        reward = -abs(obs.theta - m.x_d)
        if reward != reward:          # a NaN state (diverged): the divergence bound instead
            reward = -THETA_MAX
        if math.isfinite(tau):
            tau = loop.applied_torque      # as applied (saturated)
        if self.chattering_weight and self._tau_prev is not None and tau == tau:
            reward -= self.chattering_weight * abs(tau - self._tau_prev)
        self._tau_prev = self._tau = tau
        tw = loop.twin
        terminated = tw.status == "diverged"
        truncated = tw.done and not terminated
        return (np.array(m[:5], dtype=np.float32), float(reward), terminated, truncated,
                self._info(obs))

    def render(self):
        if self.render_mode != "ansi" or self._obs is None:
            return None
        o = self._obs
        return (f"t = {o.t:.3f} s  θ = {o.theta:+.6f} rad  x_d = {o.measurement.x_d:+.6f} rad  "
                f"τ_m = {self._tau:+.3f} Nm  mode {MODE_NAMES[o.mode]}")

    # -- internals -----------------------------------------------------------------------------
    def _info(self, obs) -> dict:
        tw = self.twin
        info = {"t": obs.t, "theta": obs.theta, "theta_dot": obs.theta_dot,
                "mode": MODE_NAMES[obs.mode], "tau_m": self._tau, "status": tw.status}
        if tw.message:
            info["message"] = tw.message
        return info

    def _twin_for(self, overrides: dict) -> Twin:
        """The twin of the scenario with its [plant] overrides, compiled once per parameter set
        (the last PLANT_CACHE sets are kept; a compile costs a few ms)."""
        if not overrides:
            return self._base
        params = plant_params(self.scenario.plant, overrides)
        if params == self.scenario.plant:
            return self._base
        tw = self._twins.get(params)
        if tw is None:
            try:
                tw = Twin(dataclasses.replace(self.scenario, plant=params))
            except ScenarioError as e:
                raise ScenarioError(e.where, e.why, "reset(options)") from None
            self._twins[params] = tw
            if len(self._twins) > PLANT_CACHE:
                self._twins.popitem(last=False)
        else:
            self._twins.move_to_end(params)
        return tw


def plant_params(base: PlantParams, overrides: dict) -> PlantParams:
    """``base`` with the ``[plant]`` overrides, each checked as in a scenario file.

    A ScenarioError (a ValueError) names an unknown key or a bad value (``plant.<key>``).
    """
    if not isinstance(overrides, dict):
        raise ScenarioError("plant", f"expected a dict of [plant] overrides, got "
                            f"{type(overrides).__name__}", "reset(options)")
    plain = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in overrides.items()}
    try:
        given = from_dict({"name": "options", "plant": plain}).plant
    except ScenarioError as e:
        raise ScenarioError(e.where, e.why, "reset(options)") from None
    return dataclasses.replace(base, **{k: getattr(given, k) for k in plain})


# -- domain randomisation ---------------------------------------------------------------------
class PlantSampler:
    """Reset options ``{"plant": {...}}`` drawn from a sweep's random ``plant.*`` keys.

    ``draw(i)`` is draw i of the sweep (the values run i's random plant keys take in
    ``a-axis sweep``: ``default_rng([seed, i, crc32("plant.<key>")])``); ``sampler(rng)`` is
    draw ``i = rng.integers(2**63 - 1)``, so a seeded rng gives the same plants. ``ignored``:
    the sweep's other [vary] keys (grid keys, other sections), which the env does not vary.
    """

    def __init__(self, dists: dict, seed: int = 0, source: str = "<dict>", ignored=()):
        if not dists:
            raise ScenarioError("vary", "no random plant.* key to draw (a key like "
                                "\"plant.mu\" = {dist = \"uniform\", low = 0.1, high = 0.2})",
                                source)
        self.dists, self.seed, self.source = dict(dists), int(seed), source
        self.ignored = tuple(ignored)

    def draw(self, i: int) -> dict:
        return {"plant": {k: d.draw(self.seed, int(i), "plant." + k)
                          for k, d in self.dists.items()}}

    def __call__(self, rng: np.random.Generator) -> dict:
        return self.draw(int(rng.integers(0, 2**63 - 1)))


def plant_sampler(sweep) -> PlantSampler:
    """A :class:`PlantSampler` from a sweep file (path) or the dict of one's content
    (``{"seed": 1, "vary": {"plant.mu": {"dist": "uniform", "low": 0.1, "high": 0.2}}}``; a
    dict needs no ``base``). Only the random ``plant.*`` keys are drawn.
    """
    load_sweep, Dist, DISTS = _sweep_api()
    if isinstance(sweep, (str, Path)):
        sw = load_sweep(sweep)
        plant = {k[len("plant."):]: d for k, d in sw.random.items() if k.startswith("plant.")}
        ignored = [k for k in sw.keys if not (k.startswith("plant.") and k in sw.random)]
        return PlantSampler(plant, sw.seed, str(sweep), ignored)
    if not isinstance(sweep, dict):
        raise TypeError(f"expected a sweep file or dict, not {type(sweep).__name__}")
    src = "<dict>"
    seed = sweep.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError("seed", f"expected an integer >= 0, got {seed!r}", src)
    vary = sweep.get("vary", {})
    if not isinstance(vary, dict):
        raise ScenarioError("vary", "expected a table of \"section.key\" = {dist = ...}", src)
    known = {f.name for f in dataclasses.fields(PlantParams)}
    dists, ignored = {}, []
    for key, spec in vary.items():
        w = f'vary."{key}"'
        if not (isinstance(key, str) and key.startswith("plant.")) or not isinstance(spec, dict):
            ignored.append(key)
            continue
        name = key[len("plant."):]
        if name not in known:
            raise ScenarioError(w, f"unknown plant key {name!r}", src)
        kind = spec.get("dist")
        if kind not in DISTS:
            raise ScenarioError(f"{w}.dist", f"unknown distribution {kind!r} "
                                f"(known: {', '.join(DISTS)})", src)
        if set(spec) != {"dist", *DISTS[kind]}:
            raise ScenarioError(w, f"dist = {kind!r} takes exactly {', '.join(DISTS[kind])}", src)
        a, b = (spec[k] for k in DISTS[kind])
        for k, v in zip(DISTS[kind], (a, b)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ScenarioError(f"{w}.{k}", f"expected a finite number, got {v!r}", src)
        if (kind == "uniform" and a > b) or (kind == "normal" and b < 0):
            raise ScenarioError(w, "needs low <= high" if kind == "uniform" else "needs std >= 0",
                                src)
        dists[name] = Dist(kind, float(a), float(b))
    return PlantSampler(dists, seed, src, ignored)


def sample_plant_options(sweep, rng: np.random.Generator) -> dict:
    """One draw of reset options ``{"plant": {...}}`` from ``sweep`` (see :func:`plant_sampler`)."""
    s = sweep if isinstance(sweep, PlantSampler) else plant_sampler(sweep)
    return s(rng)


def _as_sampler(spec):
    if spec is None or callable(spec):
        return spec
    return plant_sampler(spec)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="twin.faces.gym:AAxisEnv")
