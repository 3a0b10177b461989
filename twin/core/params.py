"""Plant parameters: what a scenario's ``[plant]`` section may override.

Every field defaults to ``None`` = "the model's value": the MJCF in ``models/a_axis`` is the one
source of the inertias (Table 4), the ratios, the mesh geometry and friction (its ``<custom>``
numerics), the load block (its body mass and position) and the motor's torque limit (the
actuator's ctrlrange). A number given here overrides the model's for that run, which is how
sweeps perturb the plant. :class:`Derived` holds the values of docs/model.md computed from them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

# Table 4 inertia names -> MJCF body whose spin inertia they are.
INERTIA_BODIES = {
    "J_w0": "worm", "J_b2": "big_pulley", "J_m": "motor_rotor", "J_e": "expansion_sleeve",
    "J_b1": "small_pulley", "J_g0": "gear", "J_s": "spindle_box", "J_c": "support_shaft",
    "J_f": "brake_fixed",
}
MOTOR_SIDE = ("J_w0", "J_b2", "J_m", "J_e", "J_b1")


def param(unit: str, source: str, default=None, *, required: bool = False, **kw):
    """A dataclass field that says how a scenario file gives it, in its metadata: ``unit``,
    ``source`` (what it is, where the value comes from), ``kind`` of value ("number",
    "integer", "bool", "string", "schedule", "pair"; by default "bool" for a bool default,
    "string" with ``choices``, else "number"), bounds ``gt``, ``ge``, ``lt``, ``le``,
    ``choices``. ``required``: no default, the file must give it. twin.core.scenario reads files
    by these alone."""
    if "kind" not in kw:
        kw["kind"] = ("bool" if isinstance(default, bool) else
                      "string" if "choices" in kw or isinstance(default, str) else "number")
    meta = {"unit": unit, "source": source, **kw}
    return field(metadata=meta) if required else field(default=default, metadata=meta)


@dataclass(frozen=True)
class PlantParams:
    """Overrides of the model's parameters (``None``: take the MJCF's value)."""

    mu: float | None = param("-", "Table 4 μ_s = 0.15 (MJCF custom mu_s)", ge=0.0)
    load_mass: float | None = param("kg", "20 kg block (MJCF body load_block)", ge=0.0)
    load_arm: float | None = param("m", "d = 0.5 m (MJCF site load_site)", ge=0.0)
    alpha_deg: float | None = param("deg", "Table 4 pressure angle 20°", gt=0.0, lt=90.0)
    lambda_deg: float | None = param("deg", "Table 4 lead angle 5°", gt=0.0, lt=90.0)
    r_w: float | None = param("m", "Table 4 worm pitch radius 0.04 m", gt=0.0)
    r_g: float | None = param("m", "Table 4 gear pitch radius 0.18 m", gt=0.0)
    i_b: float | None = param("-", "Table 4 belt ratio 2", gt=0.0)
    i_wg: float | None = param("-", "Table 4 worm-gear ratio 90", gt=0.0)
    gravity: float | None = param("m/s²", "9.80665 (MJCF option gravity)", ge=0.0)
    torque_limit: float | None = param("Nm", "±50 Nm static torque, 1FT7105 (MJCF motor "
                                       "ctrlrange); 0 = unlimited", ge=0.0)
    viscous: float = param("Nm·s/rad", "assumed 0: the paper has no bearing friction", 0.0, ge=0.0)
    mesh: str = param("-", "docs/model.md: 'paper' keeps eq. 1 as printed, 'consistent' scales C "
                       "by 1/(C0·i_wg)", "paper", choices=("paper", "consistent"))
    load_inertia: bool = param("-", "add the block's own inertia m·d² (the paper leaves it "
                               "out)", False)
    joint_limit: bool = param("-", "A-axis range [-120°, +30°] (MJCF joint range) as a rigid end "
                               "stop: the axis stops there (θ̇ := 0) and stays while pushed on it; "
                               "off by default, the paper's model has none", False)
    J_w0: float | None = param("kg m²", "Table 4", gt=0.0)
    J_b2: float | None = param("kg m²", "Table 4", gt=0.0)
    J_m: float | None = param("kg m²", "Table 4 / 1FT7105 datasheet", gt=0.0)
    J_e: float | None = param("kg m²", "Table 4", gt=0.0)
    J_b1: float | None = param("kg m²", "Table 4", gt=0.0)
    J_g0: float | None = param("kg m²", "Table 4", gt=0.0)
    J_s: float | None = param("kg m²", "Table 4", gt=0.0)
    J_c: float | None = param("kg m²", "Table 4", gt=0.0)
    J_f: float | None = param("kg m²", "Table 4", gt=0.0)

    def overrides(self) -> dict:
        """The fields that differ from the defaults."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if getattr(self, f.name) != f.default}


@dataclass(frozen=True)
class Derived:
    """The values of docs/model.md's 'Derived values', for one plant (SI units)."""

    J_w: float      # kg m², worm side: J_w0 + J_b2 + (J_m + J_e + J_b1)·i_b²
    J_g: float      # kg m², gear side: J_g0 + J_s + J_c + J_f (+ m d² with load_inertia)
    A: float        # kg m², J_w·i_wg
    C1: float       # worm drives the gear
    C2: float       # gear drives the worm (< 0: self-locking)
    C0: float       # frictionless value of both
    g1: float       # 1/(A + C1 J_g), 1/(kg m²)
    g2: float       # 1/(A + C2 J_g)
    i_b: float
    i_wg: float
    mu: float
    load_mass: float  # kg
    load_arm: float   # m
    gravity: float    # m/s²
    torque_limit: float         # Nm, math.inf = unlimited (0 in a scenario file)
    viscous: float    # Nm·s/rad on the gear
    mesh: str

    @property
    def mgd(self) -> float:
        """m·g·d (Nm): the load torque amplitude, τ_l = m g d cos θ."""
        return self.load_mass * self.gravity * self.load_arm

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}
