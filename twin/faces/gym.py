"""The twin as a Gymnasium environment: ``import twin.faces.gym`` registers ``AAxis-v0``.

A thin driver of :class:`twin.core.loop.ClosedLoop` (the agent in the controller's place): an
action is the motor torque held for one control period (``ClosedLoop.step``), the observation
is what the drive's controller sees at the next control instant. Details, bounds and domain randomisation: ``docs/gym.md``.

- Action: ``Box([-1], [1], float32)``, the motor torque as a fraction of L (Nm): the scenario
  plant's torque limit (50 Nm by default), or ``torque_bound`` (default 500 Nm when the plant
  has none). The twin saturates at the plant's limit. Any other shape than (1,) (or a plain
  number), or a bool, complex or non-numeric action, is a ValueError.
- Observation: float32 ``[θ_enc rad, θ̇_est rad/s, x_d rad, ẋ_d rad/s, ẍ_d rad/s²]`` (the
  encoder angle, the velocity estimate and the reference), a new array every call.
- Reward: ``−|θ − x_d|`` (rad; θ the true angle at the new control instant), minus
  ``chattering_weight · |τ_k − τ_{k−1}|`` (per Nm of change of the applied torque between two
  consecutive control periods; none on the first). On the step that ends an episode early,
  ``−error_bound`` (rad: the largest error possible inside the range) for this period and
  every one left: leaving never pays.
- ``truncated`` at the scenario's duration (``duration / dt_control`` steps; the registration's
  TimeLimit is 1000 steps), ``terminated`` when θ leaves the open joint range (the MJCF's,
  [−120°, +30°]) or the run diverges (a non-finite torque, |θ| ≥ THETA_MAX, |θ̇| ≥ OMEGA_MAX,
  or a MuJoCo warning: ``Twin.status``).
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
from twin.core.loop import ClosedLoop
from twin.core.sampler import parse_dist, parse_seed
from twin.core.scenario import as_scenario, from_dict, read_toml
from twin.core.twin import OMEGA_MAX, THETA_MAX, Twin
from twin.core.wormgear import MODE_NAMES

ENV_ID = "AAxis-v0"
MAX_EPISODE_STEPS = 1000         # the registration's TimeLimit: the default scenario's 10 s / 0.01 s
UNLIMITED_TORQUE_BOUND = 500.0   # Nm: the torque of action ±1 when the plant has no torque limit
REF_BOUND_MIN = 1.0              # rad, rad/s, rad/s²: the least observation bound of x_d, ẋ_d, ẍ_d
PLANT_CACHE = 8                  # compiled plants (twins) kept per env, by their parameters
OPTION_KEYS = ("plant",)
LEFT_RANGE = "left_range"        # info["status"] when the axis left its range


def default_scenario():
    """The scenario of ``AAxis-v0`` when none is given: the paper's sine test (x_d = 0.5 sin(πt)
    rad, 10 s, x0 = [0.5 rad, 0]); its plant, reference, sim and sensors (its [controller] is
    not used: the agent is the controller), as shipped in the package (twin.resources)."""
    from twin.resources import scenario_dir
    return scenario_dir("paper") / "sine_tsmc_sat.toml"


class AAxisEnv(gym.Env):
    """The A-axis twin of ``scenario`` (a Scenario, dict or path; default the paper's sine).

    ``chattering_weight`` (rad/Nm: the reward lost per Nm of torque change between control
    periods),
    ``plant_sampler`` (a sweep file or dict for :func:`plant_sampler`, or a callable
    ``rng -> {"plant": {...}}``: every reset without ``options["plant"]`` draws the true plant
    from it with the env's seeded ``np_random``), ``torque_bound`` (Nm, the torque of action
    ±1; default the plant's torque limit), ``render_mode`` None or "ansi" (one line of text per
    call).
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
        if not (isinstance(torque_bound, (int, float)) and not isinstance(torque_bound, bool)
                and 0.0 < torque_bound < math.inf):
            raise ValueError(f"torque_bound must be a finite number > 0 (Nm), got {torque_bound!r}")
        self.torque_scale = float(torque_bound)      # Nm per unit of action
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        hi = self._obs_bound()
        self.observation_space = spaces.Box(-hi, hi, dtype=np.float32)
        self.range = self._base.plant.joint_range    # rad: the A-axis range (the MJCF joint's)
        self.error_bound = self._error_bound()
        self._obs = None
        self._tau_prev = None
        self._tau = 0.0
        self._left = False

    def _error_bound(self) -> float:
        """The largest |θ − x_d| (rad) the axis can have inside its range over the episode:
        the reward of each period an episode ends early (left the range or diverged)."""
        tw = self._base
        xd = tw.task.setpoint(np.arange(tw.n_control + 1) * tw.dt_control)[0]
        lo, hi = self.range
        return float(max(np.max(hi - xd), np.max(xd - lo)))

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
        self._periods_left = self.twin.n_control
        self._left = False
        info = self._info(obs)
        info["plant"] = dict(overrides or {})
        return np.array(obs.measurement, dtype=np.float32), info

    def step(self, action):
        tau = self._action(action) * self.torque_scale
        if self._left:
            raise RuntimeError("the episode is over (θ left the range): call reset()")
        loop = self.loop
        obs = loop.step(tau)
        self._obs = obs
        m = obs.measurement
        if math.isfinite(tau):
            tau = loop.applied_torque      # as applied (saturated)
        tw = loop.twin
        lo, hi = self.range
        left = tw.status == "ok" and not lo < obs.theta < hi
        terminated = left or tw.status == "diverged"
        if terminated:     # the error bound for this period and every one the episode loses
            reward = -self.error_bound * self._periods_left
        else:
            reward = -abs(obs.theta - m.x_d)
        self._periods_left -= 1
        if self.chattering_weight and self._tau_prev is not None and tau == tau:
            reward -= self.chattering_weight * abs(tau - self._tau_prev)
        self._tau_prev = self._tau = tau
        truncated = tw.done and not terminated
        info = self._info(obs)
        if left:
            self._left = True
            info["status"] = LEFT_RANGE
            info["message"] = (f"θ = {obs.theta:.6g} rad left the range [{lo:.6g}, {hi:.6g}] "
                               f"rad at t = {obs.t:.4f} s")
        return np.array(m, dtype=np.float32), float(reward), terminated, truncated, info

    @staticmethod
    def _action(action) -> float:
        """The normalised torque of an action: shape (1,) (or a plain number), real."""
        if type(action) is np.ndarray and action.shape == (1,) and action.dtype.kind == "f":
            return action.item(0)         # the Box's own (the fast path)
        a = np.asarray(action)
        if a.dtype.kind not in "fiu":
            raise ValueError(f"the action is a real number (the normalised motor torque in "
                             f"[-1, 1]), got one of dtype {a.dtype}")
        if a.shape not in ((), (1,)):
            raise ValueError(f"the action has shape (1,) (one normalised motor torque), got "
                             f"shape {a.shape}")
        return float(a.reshape(-1)[0])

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
    (``{"seed": 1, "vary": {"plant.mu": {"dist": "uniform", "low": 0.1, "high": 0.2}}}``).
    Only its ``seed`` and its random ``plant.*`` keys are read (and checked, as ``a-axis
    sweep`` checks them); the rest (its base, grid keys, other sections) is not used.
    """
    if isinstance(sweep, (str, Path)):
        src, sweep = str(sweep), read_toml(sweep)
    elif isinstance(sweep, dict):
        src = "<dict>"
    else:
        raise TypeError(f"expected a sweep file or dict, not {type(sweep).__name__}")
    seed = parse_seed(sweep, src)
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
        dists[name] = parse_dist(spec, w, src)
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
    gym.register(id=ENV_ID, entry_point="twin.faces.gym:AAxisEnv",
                 max_episode_steps=MAX_EPISODE_STEPS)
