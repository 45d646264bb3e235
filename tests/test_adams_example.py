"""The example of docs/migrating-from-adams.md, end to end: its files are what their script writes, and the
document's commands give what it says (deltasim's torques against the ADAMS-like table within 0.1 %)."""

import json
import subprocess
import sys
from pathlib import Path

from deltasim.cli import main

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "adams"


def test_the_example_files_are_what_the_script_writes(tmp_path):
    subprocess.run([sys.executable, str(ROOT / "scripts" / "make_adams_example.py"), "--out", str(tmp_path)], check=True, capture_output=True)
    for name in ("motion.csv", "adams_torques.tab"):
        assert (tmp_path / name).read_bytes() == (EXAMPLE / name).read_bytes(), name


def test_the_documents_workflow(tmp_path, capsys):
    robot, runs = tmp_path / "robots" / "adams_delta", tmp_path / "runs"
    assert main(["model", "--geometry", str(EXAMPLE / "delta_description.json"), "--out", str(robot)]) == 0
    assert main(["torques", "--robot", str(robot), "--traj", str(EXAMPLE / "motion.csv"), "--out", str(runs), "--no-figure"]) == 0
    (table,) = runs.glob("motion-*_torques_robot-adams_delta.csv")
    argv = ["compare", str(table), str(EXAMPLE / "adams_torques.tab"), "--b-unit", "N*mm", "--b-sign", "-1", "--out", str(runs)]
    assert main(argv + ["--exclude-jumps", "10"]) == 0
    (result,) = runs.glob("compare_*.json")
    document = json.loads(result.read_text())
    assert len(document["jump_times_s"]) == 9  # three bang-bang moves: each starts, turns and stops
    for joint in document["joints"]:
        assert joint["rms_difference_relative"] < 1e-3 and joint["correlation"] > 0.9999  # measured 1-3e-4: the rods' 0.5 g
    assert "RMS(A-B)" in capsys.readouterr().out
