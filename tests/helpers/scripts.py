"""Several scripts' command lines in one child process: for tests that only need "it runs as a script", so the
child's start-up (torch, diffusers, open3d imports: seconds each) is paid once, not once per script.

Each script runs as ``python scripts/<name>.py ARGS`` would (``__main__``, ``sys.argv``, its exit status), in
the order given, in a process of its own (not pytest's: the scripts set process-wide state -- thread counts,
flushed denormals, dynamo's and oneDNN's settings, signal handlers).  Put first the script whose numbers a
test compares: the state the earlier ones leave is the later ones' starting point.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Sequence

__all__ = ["run_scripts"]

REPO = Path(__file__).resolve().parents[2]

_RUNNER = r'''
import contextlib, json, runpy, sys
for path, args, out in json.loads(sys.argv[1]):
    sys.argv = [path, *args]
    with open(out, "w") as f, contextlib.redirect_stdout(f):
        try:
            runpy.run_path(path, run_name="__main__")
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    if code:
        print(f"{path} exited with status {code}", file=sys.stderr)
        sys.exit(code)
'''


def run_scripts(calls: Sequence[tuple[str, Sequence[str]]], tmp_path: Path, timeout: int = 900,
                env: dict | None = None) -> list[str]:
    """Run ``scripts/<name>.py args`` for each ``(name, args)`` in one child process (one thread, the
    worktree first on the path); returns each one's stdout.  Fails the test, naming the script, when one exits
    with a non-zero status (the later ones do not run)."""
    outs = [tmp_path / f"{i}_{name}.out" for i, (name, _) in enumerate(calls)]
    spec = [[str(REPO / "scripts" / f"{name}.py"), list(map(str, args)), str(out)]
            for (name, args), out in zip(calls, outs)]
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "OMP_NUM_THREADS": "1", **(env or {})}
    r = subprocess.run([sys.executable, "-c", _RUNNER, json.dumps(spec)], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=timeout)
    texts = [p.read_text() if p.is_file() else "" for p in outs]
    assert r.returncode == 0, (r.stderr[-3000:], [t[-2000:] for t in texts])
    return texts
