"""twotank report: from a real `twotank simulate` run directory to report.md with the comparison
tables and PNG figures; without matplotlib, the tables alone and a clear message."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from agents.core.numeric import fmt_figure

ROOT = Path(__file__).resolve().parents[1]


def _run(args, tmp_path, pre=""):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLCONFIGDIR=str(tmp_path / "mpl"))
    code = pre + "import sys; from agents.apps.cli import main; raise SystemExit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)


def test_report_tables_and_figures(tmp_path):
    d = tmp_path / "ext"
    p = _run(["simulate", "paper-external", "--out", str(d), "--set", "duration_s=500"], tmp_path)
    assert p.returncode == 0, p.stderr
    p = _run(["report", str(d), "--out", str(tmp_path / "all.md")], tmp_path)
    assert p.returncode == 0, p.stderr
    md = (d / "report.md").read_text()
    summary = json.loads((d / "summary.json").read_text())
    for run in summary["runs"]:  # one row per law, with its numbers
        iae = run["metrics"]["iae_cm_s"]
        assert f"| {run['rig']} | {run['controller']} |" in md and fmt_figure(iae) in md
    assert "\n## Whole run" in md and "\n## Per plateau" in md and "\n## Disturbances" in md  # one level
    assert "e+" not in md and "e-0" not in md  # fixed point throughout, no 8.884e+04 next to 7.963
    for stem in ("fig_levels", "fig_pump", "fig_error", "fig_disturbance_1"):  # 460–480 s inflow: zoomed
        assert (d / f"{stem}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"]({stem}.png)" in md
        assert (d / f"{stem}.pdf").read_bytes()[:5] == b"%PDF-"
        assert b"<svg" in (d / f"{stem}.svg").read_bytes()[:2000]
    with open(d / "fig_data.csv") as f:
        rows = list(csv.reader(f))
    laws = [r["rig"] for r in summary["runs"]]
    assert rows[0][:2] == ["t_s", "r_cm"] and all(f"h1_cm.{r}" in rows[0] and f"u_applied_v.{r}" in rows[0] for r in laws)
    assert len(rows) == 1 + 5001 and float(rows[-1][0]) == 500.0
    h1 = rows[0].index(f"h1_cm.{laws[0]}")
    assert abs(float(rows[100][h1]) - np.load(d / f"{laws[0]}.npz")["h1_cm"][99]) < 1e-12  # the data as plotted
    all_md = (tmp_path / "all.md").read_text()
    assert "## " + str(d) in all_md and "\n### Whole run" in all_md


def test_report_without_matplotlib_writes_tables_and_says_so(tmp_path):
    d = tmp_path / "nom"
    assert _run(["simulate", "paper-nominal", "--out", str(d), "-c", "bc", "--set", "duration_s=100"],
                tmp_path).returncode == 0
    p = _run(["report", str(d)], tmp_path, pre="import sys; sys.modules['matplotlib'] = None; ")
    assert p.returncode == 0, p.stderr
    assert "matplotlib is not installed" in p.stderr
    md = (d / "report.md").read_text()
    assert "| bc | bc |" in md and "report` extra" in md and not (d / "fig_levels.png").exists()


def test_report_names_a_directory_without_summary(tmp_path):
    p = _run(["report", str(tmp_path)], tmp_path)
    assert p.returncode == 2 and "no summary.json" in p.stderr


def test_disturbance_table_tells_the_deviation_from_the_error_apart():
    """peak_dev_cm is headed as the deviation from the pre-disturbance error, and the literal
    peak max |h1 − r| (peak_error_cm) has its own column (no | inside a cell)."""
    from agents.apps.results.report import tables
    dist = {"kind": "inflow", "t_start_s": 460.0, "t_end_s": 480.0, "peak_dev_cm": 0.2125,
            "peak_error_cm": 1.375, "rejection_time_s": 12.5}
    md = "\n".join(tables({"runs": [{"rig": "r1", "controller": "bc", "metrics": {"disturbances": [dist]}}]}))
    assert "| peak deviation from the pre-disturbance error (cm) | peak error of h1 from r (cm) |" in md
    assert "| r1 | bc | inflow | 460.0 | 480.0 | 0.2125 | 1.375 | 12.50 |" in md
