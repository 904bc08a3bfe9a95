import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_demo_runs_end_to_end(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "demo.py"), "--out", str(tmp_path), "--views", "6",
                        "--seed", "1"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "6/6 registered" in r.stdout
    assert "KNN-densified depth AbsRel" in r.stdout
    assert len(list((tmp_path / "views").glob("*.png"))) == 6
