"""a-axis reproduce writes what docs/formats.md lists, the twin's numbers beside the paper's."""

from __future__ import annotations

import csv
import json

from twin.cli import main


def test_reproduce_writes_tables_figures_and_recordings(tmp_path, capsys):
    out = tmp_path / "repro"
    code = main(["reproduce", "--out", str(out)])
    assert code == 0
    md = (out / "table5.md").read_text()
    for label in ("PID", "TSMC (sign)", "TSMC (saturation)", "FSMC (PI)"):
        assert f"| {label} |" in md
    assert "2.462e-04" in md and "6.757e-05" in md          # the paper's figures beside
    assert "max |θ − x_d|" in md                              # the definition used
    rows = list(csv.DictReader(l for l in (out / "table5.csv").open() if not l.startswith("#")))
    by = {r["scenario"]: r for r in rows}
    # the table's twin numbers are the runs' own metrics.json numbers
    for name in ("sine_tsmc_sat", "sine_fsmc", "step_pid"):
        met = json.loads((out / "runs" / name / "metrics.json").read_text())
        assert float(by[name]["twin_disp"]) == met["max_abs_error"]
    figs = {p.name for p in (out / "figures").glob("*.png")}
    assert "comparison.png" in figs and "sine_fsmc.png" in figs and "step_pid.png" in figs
    rrds = list((out / "rrd").glob("*.rrd"))
    assert len(rrds) == len(list((out / "runs").iterdir()))
    assert "Ranking check" in capsys.readouterr().out
