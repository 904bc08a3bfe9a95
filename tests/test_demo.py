"""`make demo` end to end (small): a synthetic scene reconstructed from its images alone, compared with GT."""
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_demo_runs_end_to_end(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "demo.py"), "--out", str(tmp_path), "--views", "6",
                        "--seed", "1", "fusion=coarse",
                        "evaluation.num_samples=30000", "progress=false"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = r.stdout
    assert "6/6 registered" in out
    assert "KNN-densified SfM depth (baseline" in out and "DEPTH SOURCE: BASELINE" in out
    assert "mesh vs the GT mesh" in out and "F-score" in out
    assert (tmp_path / "work" / "mesh.ply").is_file() and (tmp_path / "work" / "report.html").is_file()
    assert f"report: {tmp_path / 'work' / 'report.html'}" in out
