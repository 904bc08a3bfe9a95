"""Paper-format tables (text / Markdown / CSV) for benchmark results and ablation sweeps."""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Sequence

__all__ = ["fmt_value", "render_table", "write_csv", "benchmark_table", "write_benchmark_tables",
           "collect_sweep", "ablation_table", "write_ablation_tables"]

# per-benchmark columns of our own metrics: (header, key, digits, unit).  The units are the paper's (DTU mm,
# distances in m, ratios as fractions), not the Replica reference script's printout (cm and %).
OUR_COLUMNS = {
    "dtu": [("Acc", "accuracy", 2, "mm"), ("Comp", "completeness", 2, "mm"), ("Chamfer", "chamfer", 2, "mm")],
    "replica": [("Acc", "accuracy", 4, "m"), ("Comp", "completion", 4, "m"), ("Prec", "precision", 3, "fraction"),
                ("Recall", "recall", 3, "fraction"), ("F-score", "fscore", 3, "fraction")],
    "scannet": [("Acc", "accuracy", 4, "m"), ("Comp", "completeness", 4, "m"), ("Prec", "precision", 3, "fraction"),
                ("Recall", "recall", 3, "fraction"), ("F-score", "fscore", 3, "fraction")],
    "waymo": [("AbsRel", "abs_rel", 3, "fraction"), ("delta1", "delta1", 3, "fraction"), ("RMSE", "rmse", 2, "m"),
              ("frames", "num_frames", 0, "count")],
}


def with_unit(header: str, unit: str | None) -> str:
    """``"Chamfer (mm)"``; the header alone without a unit."""
    return f"{header} ({unit})" if unit else header


def fmt_value(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if digits == 0:
            return str(int(round(v)))
        return f"{v:.{digits}f}"
    return str(v)


def render_table(header: Sequence[str], rows: Sequence[Sequence[str]], fmt: str = "text") -> str:
    """``markdown`` (a GitHub table) or ``text`` (aligned columns)."""
    rows = [[str(c) for c in r] for r in rows]
    if fmt == "markdown":
        out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        out += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(out)
    widths = [max(len(str(h)), *(len(r[i]) for r in rows)) if rows else len(str(h)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line([str(h) for h in header]), sep] + [line(r) for r in rows])


def write_csv(path: Path | str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if c is None else c for c in r])
    path.write_text(buf.getvalue())
    return path


def _row_departures(result: dict, row: dict | None) -> list[str]:
    """The departures from the reference protocol that apply to one table row (``None``: the average)."""
    out = []
    for d in result.get("departures") or []:
        scenes = d.get("scenes")
        if row is None or scenes is None or row.get("label") in scenes:
            out.append(d["what"])
    return out


def benchmark_table(result: dict) -> tuple[list[str], list[list[str]], list[list[Any]]]:
    """(header, formatted rows, raw rows) of a benchmark result (see ``murre.benchmarks.harness``).

    Every numeric column names its unit; the last column lists the departures from the reference
    evaluation protocol that apply to the row ("reference" when none)."""
    bench = result["benchmark"]
    cols = OUR_COLUMNS[bench]
    main = result["metric"]
    paper_cols = result.get("paper_columns", [])
    main_unit = dict((k, u) for _, k, _, u in cols).get(main) or result.get("unit") or None
    header = ["Scene"] + [with_unit(h, u) for h, _, _, u in cols]
    header += [with_unit(f"paper {m}", main_unit) for m in paper_cols]
    header += [with_unit("ours - paper Murre", main_unit), "protocol"]
    digits = dict((k, d) for _, k, d, _ in cols)
    rows_f, rows_r = [], []

    def add(label, metrics, paper, status, deps):
        raw = [label] + [metrics.get(k) if metrics else None for _, k, _, _ in cols]
        raw += [paper.get(m) for m in paper_cols]
        ours, ref = (metrics or {}).get(main), paper.get("Murre")
        delta = ours - ref if ours is not None and ref is not None else None
        raw.append(delta)
        proto = "departures: " + "; ".join(deps) if deps else "reference"
        raw.append(proto)
        f = [label] + [fmt_value(v, c[2]) for v, c in zip(raw[1:1 + len(cols)], cols)]
        f += [fmt_value(v, digits[main]) for v in raw[1 + len(cols):-2]]
        f.append(("+" if delta is not None and delta > 0 else "") + fmt_value(delta, digits[main]))
        f.append("departures (see notes)" if deps else "reference")
        if status:
            f[1] = status
        rows_f.append(f)
        rows_r.append(raw)

    for r in result["scenes"]:
        add(r["label"], r.get("metrics"), r.get("paper", {}), None if r["status"] == "ok" else r["status"],
            _row_departures(result, r))
    avg = result["average"]
    add(avg["label"], avg.get("metrics"), avg.get("paper", {}), None, _row_departures(result, None))
    return header, rows_f, rows_r


def _notes(result: dict) -> list[str]:
    lines = []
    better = "higher" if result.get("higher_is_better") else "lower"
    lines.append(f"Metric: {result['metric']} ({better} is better). Paper numbers: {result.get('paper_source', '')}.")
    if "baseline" in (result.get("depth_sources") or []):
        lines.append("**BASELINE DEPTH**: some reconstructions used the KNN-densified SfM depth (no model.checkpoint), "
                     "not Murre; these numbers are not the method's.")
    deps = result.get("departures") or []
    if deps:
        lines.append("**Departures from the reference evaluation protocol** (options set for this run; the numbers "
                     "are not the reference protocol's):")
        for d in deps:
            where = "" if d.get("scenes") is None else f" (scenes: {', '.join(d['scenes'])})"
            lines.append(f"- {d['what']}{where}")
    else:
        lines.append("Protocol: the reference evaluation code's (no departures).")
    warns = [(r["label"], w) for r in result["scenes"] for w in (r.get("warnings") or [])]
    if warns:
        lines.append("Warnings:")
        lines += [f"- {label}: {w}" for label, w in warns]
    avg = result["average"]
    if avg.get("note"):
        lines.append(avg["note"])
    oc = result.get("open_choices", {})
    if oc:
        lines.append("Open protocol choices (value used - why it is open):")
        for k, v in oc.items():
            limited = (f" (the scenes this run was limited to; the config lists `{json.dumps(v['config_value'])}`)"
                       if "config_value" in v else "")
            lines.append(f"- `{k}` = `{json.dumps(v['value'])}`{limited} - {v['note']}")
    return lines


def write_benchmark_tables(result: dict, out_dir: Path | str, stem: str | None = None) -> dict[str, Path]:
    """``<stem>.csv`` (raw numbers), ``<stem>.md`` (table + notes); returns the paths; also prints."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = stem or result["benchmark"]
    header, rows_f, rows_r = benchmark_table(result)
    paths = {"csv": write_csv(out_dir / f"{stem}.csv", header, rows_r)}
    md = [f"# {result['benchmark']}: ours vs the paper", "", render_table(header, rows_f, "markdown"), ""]
    md += _notes(result)
    (out_dir / f"{stem}.md").write_text("\n".join(md) + "\n")
    paths["md"] = out_dir / f"{stem}.md"
    return paths


def text_report(result: dict) -> str:
    header, rows_f, _ = benchmark_table(result)
    return "\n".join([render_table(header, rows_f, "text"), ""] + _notes(result))


# ----------------------------------------------------------------------------------------------------
# sweeps (Hydra multirun)


def collect_sweep(sweep_dir: Path | str) -> list[dict]:
    """Every ``results.json`` below a Hydra sweep folder (one per job), sorted by job number."""
    sweep_dir = Path(sweep_dir)
    found = []
    for p in sweep_dir.rglob("results.json"):
        try:
            r = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        r["_path"] = str(p)
        try:
            r["_job"] = int(p.parent.name)
        except ValueError:
            r["_job"] = 10**9
        found.append(r)
    return sorted(found, key=lambda r: (r["_job"], r["_path"]))


# the ablations' factors, under configs/reconstruct.yaml's keys (the variants' settings, dotted)
ABLATION_FACTORS = ("model.num_inference_steps", "model.ensemble_size", "model.alignment", "conditioning.knn_k",
                    "conditioning.use_distance", "sfm.matcher")


def ablation_table(results: Sequence[dict], paper_rows: Sequence[dict] | None = None
                   ) -> tuple[list[str], list[list[str]], list[list[Any]]]:
    """One row per sweep job: variant, the factors that vary, s/view, our average metric, the paper's."""
    paper = {r["variant"]: r for r in (paper_rows or [])}
    factors = [f for f in ABLATION_FACTORS if any(r.get("variant_settings", {}).get(f) is not None for r in results)]
    metric = results[0]["metric"] if results else "metric"
    unit = (results[0].get("unit") or None) if results else None
    header = ["variant", "benchmark"] + factors + ["time (s / view)", with_unit(metric, unit), "paper time (s / view)",
                                                   "paper F-score on Replica (fraction)"]
    rows_f, rows_r = [], []
    for r in results:
        vs = r.get("variant_settings", {})
        name = r.get("variant") or f"job{r['_job']}"
        p = paper.get(name, {})
        t = r.get("timing", {}).get("seconds_per_view")
        ours = r["average"].get("metrics", {}).get(r["metric"])
        raw = [name, r["benchmark"]] + [vs.get(f) for f in factors] + [t, ours, p.get("time_s"), p.get("fscore")]
        rows_r.append(raw)
        rows_f.append([name, r["benchmark"]] + [fmt_value(vs.get(f)) for f in factors]
                      + [fmt_value(t, 3), fmt_value(ours, 3), fmt_value(p.get("time_s"), 3), fmt_value(p.get("fscore"), 3)])
    return header, rows_f, rows_r


def write_ablation_tables(sweep_dir: Path | str, name: str = "ablation", paper_rows=None) -> dict[str, Path] | None:
    results = collect_sweep(sweep_dir)
    if not results:
        return None
    header, rows_f, rows_r = ablation_table(results, paper_rows)
    sweep_dir = Path(sweep_dir)
    paths = {"csv": write_csv(sweep_dir / f"{name}.csv", header, rows_r)}
    note = ("Paper values: murre_paper.tex tab:ablation-speed / tab:ablation-knn / tab:ablation-sfm (Replica, "
            "F-score@5cm; paper timings: one A6000, 680x1200, batch 1). Our timings: mean `timings.total` of the "
            "depth/<name>.json sidecars (this machine).")
    (sweep_dir / f"{name}.md").write_text("\n".join([f"# {name}", "", render_table(header, rows_f, "markdown"), "", note]) + "\n")
    paths["md"] = sweep_dir / f"{name}.md"
    print(render_table(header, rows_f, "text"))
    return paths
