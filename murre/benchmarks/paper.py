"""The paper's numbers (transcribed into ``data/benchmarks/*.csv`` from ``murre_paper.tex``) and scene lists."""
from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from murre.evaluation.common import EvaluationError, repo_data_dir

__all__ = ["PaperTable", "paper_table", "paper_ablations", "read_csv_rows", "waymo_static32", "replica_scenes",
           "scannet_scenes", "PAPER_TABLES"]

#: benchmark -> (csv file, LaTeX label of the table it was transcribed from)
PAPER_TABLES = {"dtu": ("dtu_paper.csv", "tab:dtu-all"), "replica": ("replica_paper.csv", "tab:replica-all"),
                "scannet": ("scannet_paper.csv", "tab:scannet-all"), "waymo": ("waymo_paper.csv", "tab:waymo-all")}


def read_csv_rows(path: Path | str) -> list[dict[str, str]]:
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: data file does not exist")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return list(csv.DictReader(lines))


def _num(s: str | None) -> float | None:
    s = (s or "").strip()
    return float(s) if s else None


@dataclass
class PaperTable:
    label: str  # LaTeX label
    methods: list[str]
    cells: dict[str, dict[str, float | None]]  # row (paper's scene name) -> method -> value
    average: dict[str, float | None]

    def value(self, row: str, method: str) -> float | None:
        return self.cells.get(row, {}).get(method)


@lru_cache(maxsize=None)
def _paper_table(benchmark: str, data_dir: str) -> PaperTable:
    if benchmark not in PAPER_TABLES:
        raise EvaluationError(f"no paper table for benchmark {benchmark!r} (have {sorted(PAPER_TABLES)})")
    fn, label = PAPER_TABLES[benchmark]
    rows = read_csv_rows(Path(data_dir) / fn)
    methods = [k for k in rows[0] if k != "scene"]
    cells, avg = {}, {}
    for r in rows:
        vals = {m: _num(r[m]) for m in methods}
        if r["scene"] == "Average":
            avg = vals
        else:
            cells[r["scene"]] = vals
    return PaperTable(label, methods, cells, avg)


def paper_table(benchmark: str, data_dir: Path | str | None = None) -> PaperTable:
    return _paper_table(benchmark, str(data_dir or repo_data_dir()))


def paper_ablations(data_dir: Path | str | None = None) -> list[dict]:
    rows = read_csv_rows(Path(data_dir or repo_data_dir()) / "paper_ablations.csv")
    out = []
    for r in rows:
        out.append({"table": r["table"], "variant": r["variant"], "time_s": _num(r["time_s"]),
                    "fscore": _num(r["fscore"]),
                    **{k: r[k] for k in ("num_inference_steps", "ensemble_size", "alignment", "knn_k", "use_distance", "sfm")}})
    return out


def waymo_static32(data_dir: Path | str | None = None) -> list[dict]:
    """NOTR index -> segment, short name (the paper's row label), StreetSurf frame range."""
    out = []
    for r in read_csv_rows(Path(data_dir or repo_data_dir()) / "waymo_static32.csv"):
        out.append({"index": r["notr_index"], "segment": r["segment"], "short": r["short"],
                    "start": int(r["streetsurf_cfg_start"]) if r["streetsurf_cfg_start"] else None,
                    "n_frames": int(r["streetsurf_cfg_nframes"]) if r["streetsurf_cfg_nframes"] else None})
    return out


def replica_scenes(data_dir: Path | str | None = None) -> dict[str, dict]:
    return {r["scene"]: r for r in read_csv_rows(Path(data_dir or repo_data_dir()) / "replica_scenes.csv")}


def scannet_scenes(data_dir: Path | str | None = None) -> dict[str, dict]:
    out = {}
    for r in read_csv_rows(Path(data_dir or repo_data_dir()) / "scannet_scenes.csv"):
        out[r["scene"]] = {"monosdf_scan": r["monosdf_scan"], "scale": float(r["scale"]),
                           "offset": [float(r["offset_x"]), float(r["offset_y"]), float(r["offset_z"])]}
    return out
