"""examples/milp_comparison.py: stlpy's MILP of the Loop task, solved by HiGHS (optional peers)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("stlpy")
pytest.importorskip("highspy")

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "milp_comparison.py"


def test_milp_paths_satisfy_the_loop_task_on_the_maps_signed_distance_field(tmp_path):
    out = tmp_path / "milp.json"
    subprocess.run([sys.executable, str(SCRIPT), "--horizons", "20", "--sweep-maps", "1", "--maps", "1",
                    "--horizon", "20", "--time-limit", "60", "--out", str(out)], check=True, capture_output=True)
    row = json.loads(out.read_text())["sweep"][0]
    assert row["horizon"] == 20 and row["binaries"] > 0
    # the MILP's encoding is conservative (inscribed squares, grown obstacles): an optimal path
    # satisfies phi on the exact signed distance field too
    assert row["optimal"] == row["paths_found"] == 1
    assert row["phi_satisfied"] == 1 and min(row["phi"]) > 0
