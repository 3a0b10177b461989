"""Building a scenario's FMI 2.0 co-simulation FMU with pythonfmu: the slave
(twin/faces/fmu_slave.py), the scenario and the twin's own packages, and a model description
completed with units, exact parameter start values and the outputs' initial unknowns.

pythonfmu is an optional dependency (the ``[fmi]`` extra): only this module and the slave
import it.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import zipfile
from dataclasses import fields
from pathlib import Path
from xml.etree import ElementTree as ET

from twin.outputs.files import atomic_path
from twin.core.params import PlantParams
from twin.core.scenario import Scenario, to_toml

SLAVE = Path(__file__).with_name("fmu_slave.py")
CONFIG, SCENARIO = "a_axis_fmu.json", "a_axis_scenario.toml"

# FMI unit name -> SI base-unit exponents (and factor to the base units)
UNIT_DEFS = {
    "rad": {"rad": 1}, "rad/s": {"rad": 1, "s": -1}, "N.m": {"kg": 1, "m": 2, "s": -2},
    "deg": {"rad": 1, "factor": math.pi / 180.0}, "kg": {"kg": 1}, "m": {"m": 1},
    "m/s2": {"m": 1, "s": -2}, "kg.m2": {"kg": 1, "m": 2},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}
# the units PlantParams states -> FMI unit names ("-": dimensionless, no unit)
PARAM_UNITS = {"Nm": "N.m", "kg m²": "kg.m2", "m/s²": "m/s2", "Nm·s/rad": "N.m.s/rad",
               "deg": "deg", "kg": "kg", "m": "m", "-": None}
SIGNAL_UNITS = {"tau_m": "N.m", "tau_cut": "N.m", "x_d": "rad", "theta": "rad",
                "theta_dot": "rad/s", "theta_meas": "rad"}


def parameters(sc: Scenario, plant) -> tuple[dict, dict, dict]:
    """The FMU's parameters: values (the scenario's, else the model's), docs and units."""
    values, docs, units = {}, {}, {}
    for f in fields(PlantParams):
        v = getattr(sc.plant, f.name)
        if v is None:
            v = plant.values[f.name]
        name = f"plant.{f.name}"
        values[name] = v if isinstance(v, (bool, str)) else float(v)
        unit = f.metadata.get("unit", "-")
        docs[name] = f"{f.metadata.get('source', '')} ({unit})"
        units[name] = PARAM_UNITS[unit]
    values["sensors.encoder_step_deg"] = float(sc.sensors.encoder_step_deg)
    docs["sensors.encoder_step_deg"] = "encoder measuring step (deg); 0 = ideal angle"
    units["sensors.encoder_step_deg"] = "deg"
    values["sensors.velocity"] = sc.sensors.velocity
    docs["sensors.velocity"] = ("velocity the controller sees: estimate (encoder difference "
                                "per control period) or ideal")
    units["sensors.velocity"] = None
    return values, docs, units


def build(prep, out: str | Path, with_controller: bool = False) -> Path:
    """Write the FMU of a prepared scenario (twin.core.runner.Prepared) to ``out`` (atomically)."""
    from pythonfmu.builder import FmuBuilder

    sc, plant = prep.scenario, prep.plant
    values, docs, units = parameters(sc, plant)
    config = {"with_controller": bool(with_controller), "dt_physics": sc.sim.dt_physics,
              "dt_control": sc.sim.dt_control, "parameters": values, "docs": docs,
              "description": f"A-axis twin, scenario {sc.name}" +
                             (f" with its {sc.controller.kind} controller" if with_controller
                              else "")}
    with tempfile.TemporaryDirectory(prefix="a_axis_fmu_") as tmp:
        src = Path(tmp) / "src"
        src.mkdir()
        script = src / "a_axis_slave.py"
        shutil.copy2(SLAVE, script)
        (src / CONFIG).write_text(json.dumps(config, indent=1), encoding="utf-8")
        (src / SCENARIO).write_text(to_toml(sc.to_dict(plant.values, prep.controller_params)),
                                    encoding="utf-8")
        project = [src / CONFIG, src / SCENARIO] + stage_packages(Path(tmp) / "packages")
        fmu = FmuBuilder.build_FMU(script, dest=Path(tmp) / "AAxis.fmu", project_files=project)
        description = complete(zipfile.ZipFile(fmu).read("modelDescription.xml"), values, units)
        with atomic_path(out) as t:
            with zipfile.ZipFile(fmu) as zin, zipfile.ZipFile(t, "w", zipfile.ZIP_DEFLATED) as z:
                for item in zin.infolist():
                    if item.filename == "modelDescription.xml":
                        z.writestr(item.filename, description)
                    elif "/__pycache__/" not in item.filename:
                        z.writestr(item, zin.read(item.filename))
    return Path(out)


def stage_packages(dest: Path) -> list[Path]:
    """Copies of what the slave imports, laid out as installed: ``twin`` (with the MJCF model
    inside, as ``twin/models``, where twin.resources looks for it outside a source tree) and
    ``controllers``."""
    import controllers
    import twin
    from twin import resources
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    pkg = dest / "twin"
    shutil.copytree(Path(twin.__file__).parent, pkg, ignore=skip)
    shutil.copytree(resources.model_dir().parent, pkg / "models", ignore=skip,
                    dirs_exist_ok=True)
    shutil.copytree(Path(controllers.__file__).parent, dest / "controllers", ignore=skip)
    return [pkg, dest / "controllers"]


def complete(xml: bytes, values: dict, units: dict) -> bytes:
    """pythonfmu's model description with unit definitions, units on the Reals, parameter
    start values written exactly (repr) and the outputs listed as initial unknowns."""
    root = ET.fromstring(xml)
    used = set()
    variables = root.find("ModelVariables")
    outputs = []
    for i, sv in enumerate(variables.findall("ScalarVariable"), start=1):
        name = sv.get("name")
        unit = units.get(name, SIGNAL_UNITS.get(name))
        real = sv.find("Real")
        if real is not None:
            if unit:
                real.set("unit", unit)
                used.add(unit)
            if name in values and real.get("start") is not None:
                real.set("start", repr(float(values[name])))
        if sv.get("causality") == "output":
            outputs.append(i)
    unit_defs = ET.Element("UnitDefinitions")
    for u in sorted(used):
        el = ET.SubElement(unit_defs, "Unit", name=u)
        spec = dict(UNIT_DEFS[u])
        factor = spec.pop("factor", None)
        attrs = {k: str(v) for k, v in spec.items()}
        if factor is not None:
            attrs["factor"] = repr(factor)
        ET.SubElement(el, "BaseUnit", attrs)
    children = list(root)
    at = children.index(root.find("CoSimulation")) + 1
    root.insert(at, unit_defs)
    structure = root.find("ModelStructure")
    if outputs:
        init = ET.SubElement(structure, "InitialUnknowns")
        for i in outputs:
            ET.SubElement(init, "Unknown", index=str(i))
    ET.indent(root)
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def main(args) -> int:
    """The ``a-axis fmu`` command (twin/cli.py parses the arguments)."""
    from twin.errors import ScenarioError
    from twin.outputs.files import check_writable
    from twin.outputs.report import EXIT_OK, cannot_write, fail
    from twin.core.runner import prepare
    from twin.core.scenario import load_scenario
    try:
        # an FMU computes no metrics: their window must not refuse a duration (--set)
        sc = load_scenario(args.scenario, [*args.set, "metrics.settle_time=0"])
        src = sc.source
        try:
            import pythonfmu  # noqa: F401  (the builder, needed now)
        except ImportError as e:
            raise ScenarioError("fmu", f"building an FMU needs pythonfmu ({e}): "
                                "pip install 'a-axis-twin[fmi]'", src) from None
        out = Path(args.output)
        if out.suffix != ".fmu":
            raise ScenarioError("-o", f"the FMU file must end in .fmu, got {out}", src)
        check_writable(out, "-o", src)
        if math.isinf(sc.sim.duration):
            raise ScenarioError("sim.duration", "a-axis fmu needs a finite duration (s), "
                                "not inf", src)
        prep = prepare(sc)
    except ScenarioError as e:
        return fail(e)
    try:
        build(prep, out, with_controller=args.with_controller)
    except OSError as e:
        return cannot_write(e, out)
    inputs = "x_d (rad), tau_cut (Nm)" if args.with_controller else "tau_m, tau_cut (Nm)"
    print(f"{sc.name}: wrote {out} (FMI 2.0 co-simulation; inputs {inputs}; outputs theta, "
          f"theta_dot, theta_meas, mode; physics step {sc.sim.dt_physics:g} s)")
    return EXIT_OK
