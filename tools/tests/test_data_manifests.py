"""docs/data's manifests: every grid folder says what it is, with the command, the report command, and the card
and code of each of its runs -- and names exactly the runs the folder holds."""

import json
import re
import shlex
from pathlib import Path

import pytest

from apps.report import ReportConfig
from learn.config import cli

DATA = Path(__file__).resolve().parents[2] / "docs" / "data"
GRIDS = sorted(
    p for p in DATA.iterdir() if p.is_dir() and any((r / "config.json").exists() for r in p.iterdir())
)


def test_there_are_grids_to_check():
    assert len(GRIDS) >= 10


@pytest.mark.parametrize("grid", GRIDS, ids=lambda p: p.name)
def test_a_grids_manifest_names_its_runs_their_cards_and_a_report_command_that_parses(grid):
    manifest = json.loads((grid / "manifest.json").read_text())
    assert {"about", "date", "command", "report", "page", "runs"} <= set(manifest)
    runs = {p.name for p in grid.iterdir() if (p / "config.json").exists()}
    assert set(manifest["runs"]) == runs
    for name, where in manifest["runs"].items():
        assert where["card"], name
        assert where["commit"] is None or re.match(r"^[0-9a-f]{7}\b", where["commit"]), name
    words = shlex.split(manifest["report"])
    assert words[:3] == ["python", "-m", "apps.report"] and words[3] == f"docs/data/{grid.name}"
    report = cli(ReportConfig, words[3:])
    assert report.roots == [Path(f"docs/data/{grid.name}")]
