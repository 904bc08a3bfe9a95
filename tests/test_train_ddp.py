"""Two-process DDP on CPU (gloo) through the real entry point: replicas stay identical, ranks see
different data."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_two_process_ddp_keeps_replicas_identical(debug_data, tmp_path):
    """Takes > 20 s: the real entry point under DDP (gloo) is two processes that each import torch, Lightning
    and diffusers and meet at every step; one launch checks every step's replicas."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    env.pop("LOCAL_RANK", None)
    cmd = [sys.executable, str(REPO / "scripts" / "train.py"), "experiment=debug", "trainer=ddp_cpu", "callbacks=ddp_check",
           f"paths.data_dir={debug_data}", f"paths.log_dir={tmp_path / 'logs'}", "logger=none", "threads=1",
           "trainer.max_steps=2", "trainer.val_check_interval=2"]
    try:
        r = subprocess.run(cmd, cwd=str(REPO), env=env, capture_output=True, text=True, timeout=420)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"DDP run timed out: {(e.stderr or b'')[-2000:]}")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    found = list((tmp_path / "logs").rglob("replicas.json"))
    assert len(found) == 1, found
    records = json.loads(found[0].read_text())
    assert [rec["when"] for rec in records] == ["step 1", "step 2", "end"]
    for rec in records:
        assert rec["world_size"] == 2 and len(rec["weights"]) == 2
        assert rec["replicas_equal"], rec
        assert rec["data_distinct"], rec  # each rank trained on its own share of the batch
    assert records[0]["weights"][0] != records[-1]["weights"][0]  # and the weights did change
