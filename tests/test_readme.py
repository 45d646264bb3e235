"""The README's CLI tour, run as written, in order, from an empty folder (holding a copy of the clone's examples/).

The commands are parsed out of the README's fenced block (so the test follows the README: a
command added there is run here, a command that stops working fails here). `deltasim` is found on
PATH as after activating the virtual environment the README tells the reader to activate.
"""

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def tour_commands(text: str) -> list[str]:
    """The shell commands of the fenced block under '## CLI tour' (a here-document is one command with its body)."""
    section = text.split("\n## CLI tour\n", 1)[1]
    block = section.split("```sh\n", 1)[1].split("\n```", 1)[0]
    lines = block.splitlines()
    commands = []
    i = 0
    while i < len(lines):
        line = lines[i]
        i += 1
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        heredoc = re.search(r"<<-?\s*'?(\w+)'?", line)
        if heredoc:
            end = lines.index(heredoc.group(1), i)
            line = "\n".join(lines[i - 1:end + 1])
            i = end + 1
        commands.append(line)
    return commands


def test_the_tour_parser_reads_every_command():
    commands = tour_commands(README.read_text())
    assert len(commands) >= 15
    assert all(c.startswith(("deltasim ", "cat > ")) for c in commands), commands
    heredoc = next(c for c in commands if c.startswith("cat > "))
    assert heredoc.endswith("\nEOF") and heredoc.count("\n") == 2  # the JSON line travels with its command
    # every line of the block is run: as a command, or as the body of the here-document
    block = README.read_text().split("\n## CLI tour\n", 1)[1].split("```sh\n", 1)[1].split("\n```", 1)[0]
    assert sum(c.count("\n") + 1 for c in commands) == len([line for line in block.splitlines() if line.strip()])


@pytest.mark.slow(60)
def test_every_tour_command_works_as_written_from_an_empty_folder(tmp_path):
    import shutil

    shutil.copytree(ROOT / "examples", tmp_path / "examples")  # what a clone has beside the tour's own files
    env = dict(os.environ, PATH=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]), MUJOCO_GL="egl")
    env.pop("DELTASIM_TRACEBACK", None)
    timings = []
    for command in tour_commands(README.read_text()):
        started = time.perf_counter()
        proc = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", command], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=600)
        timings.append((round(time.perf_counter() - started, 1), command.split("#")[0].strip()[:60]))
        assert proc.returncode == 0, f"{command}\nexit {proc.returncode}\n{proc.stderr[-3000:]}"
    runs = tmp_path / "runs"
    for name in ("T1_fopid.mcap", "T2_fopid.mcap", "T2_iopid_payload_gains-tuned_tracking.png", "my_path_fopid_noise_seed3.mcap",
                 "T1_fopid_physical.json", "T1_fopid_model-T1_fopid_physical.metrics.json", "batch/report.md",
                 "replay/T1_fopid_tracking.png", "../robots/my_robot/robot.json",
                 "my_campaign/results.parquet", "my_campaign/report.md", "delta.fmu"):
        assert (runs / name).is_file(), name
    assert (tmp_path / "T1.mp4").stat().st_size > 10_000
    print("tour timings (s):", timings)
