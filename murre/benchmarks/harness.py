"""The benchmark harness behind ``scripts/evaluate.py``: (optionally) reconstruct every scene, score it with
the benchmark's protocol, and write the paper-format table (CSV, Markdown), ``results.json`` and plots.

Config: ``configs/evaluate.yaml`` with the benchmark's node; the schema, with every default, is
:mod:`murre.benchmarks.config` (:class:`~murre.benchmarks.config.EvaluateOptions` and one dataclass per
benchmark); :func:`evaluate` checks the config against it (:func:`~murre.benchmarks.config.evaluate_config`).

``pred`` is a template (``{scene_root}``, ``{scene}``, ``{work_name}``, ``{data_root}``, ``{benchmark}``,
``{label}``, ``{pred_root}``) of a scene's reconstruction folder (``mesh.ply`` / ``points.ply`` / ``depth/``)
or geometry file; without it ``<pred_root>/<scene>``, else ``<scene_root>/<scene>/<work_name>``.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from murre.benchmarks import dtu, replica, scannet, waymo
from murre.benchmarks.base import SceneSpec, config_get, fill_template
from murre.benchmarks.config import evaluate_config
from murre.benchmarks.paper import PAPER_TABLES, paper_table
from murre.benchmarks.plots import error_histogram, scene_bar_chart
from murre.benchmarks.tables import text_report, write_benchmark_tables
from murre.core.cli import quote_override
from murre.core.errors import UsageError
from murre.core.schema import verbatim
from murre.evaluation.common import EvaluationError
from murre.reconstruct import reconstruct
from murre.scene import write_known_model
from murre.scene.importers import populate_scene_images

__all__ = ["SceneSpec", "BENCHMARKS", "evaluate", "scene_specs", "prediction_path", "open_choices",
           "config_departures", "prepare_scene", "reconstruct_scene", "to_plain", "merge_results"]


def to_plain(cfg) -> dict:
    """A resolved plain dict.  Of an ablation's variants only the selected one is resolved (the others
    may name checkpoints that are not set)."""
    try:
        from omegaconf import DictConfig, OmegaConf, open_dict

        if isinstance(cfg, DictConfig):
            sel = OmegaConf.select(cfg, "ablation.variant", default=None)
            if not (sel and isinstance(OmegaConf.select(cfg, "ablation.variants", default=None), DictConfig)):
                return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
            from omegaconf.errors import InterpolationToMissingValueError, MissingMandatoryValue

            sel = str(sel)
            chosen = {}
            node = OmegaConf.select(cfg, f"ablation.variants.{sel}", default=None)
            for k in (node.keys() if node is not None else []):
                try:  # a knob naming an unset checkpoint stays "???" (an error only if it is used)
                    v = node[k]
                    chosen[str(k)] = OmegaConf.to_container(v, resolve=True) if isinstance(v, DictConfig) else v
                except (MissingMandatoryValue, InterpolationToMissingValueError):
                    chosen[str(k)] = "???"
            rest = cfg.copy()
            with open_dict(rest):
                rest.ablation.variants = {}
                rest.ablation.pop("checkpoints", None)
            out = OmegaConf.to_container(rest, resolve=True)
            out["ablation"]["variants"] = {sel: chosen} if node is not None else {}
            return out  # type: ignore[return-value]
    except ImportError:  # pragma: no cover
        pass
    return json.loads(json.dumps(cfg))


# ----------------------------------------------------------------------------------------------------
# scenes (each benchmark module's ``specs``)


def scene_specs(cfg: dict) -> list[SceneSpec]:
    b = cfg["benchmark"]
    keys = cfg.get("scenes") or b["scenes"]
    if isinstance(keys, (int, float)) and not isinstance(keys, bool):  # one scene per sweep job: scenes=3
        keys = [keys]
    if isinstance(keys, str):
        keys = [s for s in re.split(r"[,\s]+", keys) if s]
    return BENCHMARKS[b["name"]]["specs"](cfg, list(keys))


def prediction_path(cfg: dict, spec: SceneSpec) -> Path:
    tpl = cfg["pred"] or ("{pred_root}/{scene}" if cfg["pred_root"] else "{scene_root}/{scene}/{work_name}")
    return Path(fill_template(tpl, scene_root=cfg["scene_root"] or "", scene=spec.key, work_name=cfg["work_name"],
                              data_root=cfg["data_root"], benchmark=cfg["benchmark"]["name"], label=spec.label,
                              pred_root=cfg["pred_root"] or ""))


# ----------------------------------------------------------------------------------------------------
# run=true: a murre scene folder per benchmark scene


def _remove_stale_images(scene_dir: Path, keep: set[str]) -> None:
    """A re-prepared scene (another view selection) must not keep images of the previous one; only in
    folders this harness made (marked by ``benchmark_scene.json``)."""
    img = scene_dir / "images"
    if not img.is_dir():
        return
    stale = [p for p in img.rglob("*") if (p.is_file() or p.is_symlink()) and p.relative_to(img).as_posix() not in keep]
    if not stale:
        return
    if not (scene_dir / "benchmark_scene.json").is_file():
        raise EvaluationError(f"{img}: holds images outside the benchmark's selection ({stale[0].name}, ...); "
                              "use an empty scene_root")
    for p in stale:
        p.unlink()


def prepare_scene(cfg: dict, spec: SceneSpec, scene_dir: Path) -> Path:
    """Write ``scene_dir/images`` (links to the selected views) and ``scene_dir/sparse/0`` (their known
    cameras, murre's conventions) for one benchmark scene; returns ``scene_dir``."""
    try:
        views, image_dir = BENCHMARKS[cfg["benchmark"]["name"]]["views"](cfg, spec)
        if not views:
            raise EvaluationError(f"{spec.data_dir}: no views selected")
        scene_dir.mkdir(parents=True, exist_ok=True)
        _remove_stale_images(scene_dir, {v.name for v in views})
        populate_scene_images(scene_dir, views, image_dir, mode=cfg["benchmark"]["prepare"]["link_mode"])
        write_known_model(scene_dir, views)
    except UsageError as e:
        raise EvaluationError(str(e)) from None
    (scene_dir / "benchmark_scene.json").write_text(json.dumps(
        {"benchmark": cfg["benchmark"]["name"], "scene": spec.key, "source": str(spec.data_dir),
         "views": [v.name for v in views]}, indent=2))
    return scene_dir


def dotted(d: Mapping | None, prefix: str = "") -> dict:
    """A nested mapping of settings as ``{"model.num_inference_steps": 10, ...}`` (the override keys)."""
    out = {}
    for k, v in (d or {}).items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(dotted(v, key))
        else:
            out[key] = v
    return out


def recon_overrides(cfg: dict) -> list[str]:
    """Hydra overrides for the reconstruction command: the benchmark's, the knobs of ``recon.settings`` and of
    the selected ablation variant (both under configs/reconstruct.yaml's own keys, nested: ``model:
    {num_inference_steps: 10}`` is ``model.num_inference_steps=10``) and ``recon.overrides``."""
    r = cfg["recon"]
    knobs = dotted(r["settings"])
    ab = cfg["ablation"] or {}
    if ab.get("variant"):
        variants = ab.get("variants") or {}
        if ab["variant"] not in variants:
            raise EvaluationError(f"ablation variant {ab['variant']!r} not in {sorted(variants)}")
        knobs.update(dotted(variants[ab["variant"]]))
    out = list(cfg["benchmark"]["recon_overrides"])
    for k, v in knobs.items():
        if v is None:
            continue
        if v == "???":
            raise EvaluationError(f"recon setting {k!r} is not set (for ablations: set ablation.checkpoints.*, "
                                  f"or the environment variable the config names)")
        vv = str(v).lower() if isinstance(v, bool) else v
        out.append(f"{k}={vv}")
    out += list(r["overrides"])
    return out


def reconstruct_scene(cfg: dict, scene_dir: Path, work_dir: Path) -> dict:
    """Run the reconstruction on a prepared scene: ``murre.reconstruct.reconstruct`` (``recon.mode=api``,
    the default) or ``scripts/reconstruct.py`` in a subprocess (``recon.mode=subprocess``).  Returns
    ``{"seconds", "depth_source", "overrides"}``."""
    r = cfg["recon"]
    t0 = time.perf_counter()
    if r["mode"] == "api":  # composed here: the folder is data, never an interpolation
        overrides = [f"{r['work_key']}={verbatim(str(work_dir))}", *recon_overrides(cfg)]
        log = print if r["stream_output"] else (lambda msg: None)
        try:
            res = reconstruct(scene_dir, overrides=overrides, log=log)
        except UsageError as e:
            raise EvaluationError(f"reconstruction of {scene_dir} failed: {e}") from None
        return {"seconds": time.perf_counter() - t0, "depth_source": res.depth_source, "overrides": overrides}
    # the script keeps the paths of its command line verbatim itself (murre.reconstruct.PATH_KEYS)
    overrides = [f"{r['work_key']}={quote_override(str(work_dir))}", *recon_overrides(cfg)]
    _reconstruct_subprocess(cfg, scene_dir, overrides)
    source = None
    run_json = Path(work_dir) / "run.json"
    if run_json.is_file():
        source = (json.loads(run_json.read_text()).get("summary") or {}).get("depth_source")
    return {"seconds": time.perf_counter() - t0, "depth_source": source, "overrides": overrides}


def _reconstruct_subprocess(cfg: dict, scene_dir: Path, overrides: list[str]) -> None:
    r = cfg["recon"]
    script = Path(r["script"])
    if not script.is_absolute():
        script = Path(__file__).resolve().parents[2] / script
    if not script.is_file():
        raise EvaluationError(f"{script}: reconstruction command not found (run=true needs it)")
    cmd = [sys.executable, str(script), f"{r['scene_key']}={quote_override(str(scene_dir))}", *overrides]
    proc = subprocess.run(cmd, capture_output=not r["stream_output"], text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or "")[-2000:] if proc.stderr else ""
        raise EvaluationError(f"reconstruction failed for {scene_dir} (exit {proc.returncode}): {' '.join(cmd)}\n{tail}")


# ----------------------------------------------------------------------------------------------------


BENCHMARKS: dict[str, dict[str, Callable]] = {  # name -> the benchmark module's hooks
    m.__name__.rsplit(".", 1)[1]: {"specs": m.specs, "score": m.score, "views": m.views}
    for m in (dtu, replica, scannet, waymo)
}


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return (isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b)
                and all(_same(x, y) for x, y in zip(a, b)))
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
        return a is b or a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return bool(np.isclose(float(a), float(b), rtol=1e-9, atol=0.0))
    return str(a) == str(b)


def config_departures(cfg: dict) -> list[dict]:
    """The settings that differ from the reference evaluation code's: ``benchmark.reference`` maps dotted
    config keys to the reference's values; every key set otherwise is a departure."""
    out = []
    for k, ref in cfg["benchmark"]["reference"].items():
        v = config_get(cfg, k)
        if not _same(v, ref):
            out.append({"what": f"`{k}` = {json.dumps(v, default=str)} (reference: {json.dumps(ref, default=str)})",
                        "key": k, "value": v, "reference": ref, "scenes": None})
    return out


def _scene_departures(rows: list[dict], n_scored: int) -> list[dict]:
    """Departures the scorers reported per scene (e.g. DTU point clouds culled), one entry each."""
    by: dict[str, list[str]] = {}
    for r in rows:
        for d in r.get("departures") or []:
            by.setdefault(d, []).append(r["label"])
    return [{"what": d, "key": None, "scenes": None if len(labels) == n_scored else labels} for d, labels in by.items()]


def open_choices(cfg: dict) -> dict:
    """``{dotted key: {value, note}}`` for every open protocol choice the benchmark config marks."""
    out = {}
    for k, note in cfg["benchmark"]["open_choices"].items():
        out[k] = {"value": config_get(cfg, k), "note": note}
    return out


def _timing(pred: Path) -> dict:
    """Per-view timings from murre's ``depth/<name>.json`` sidecars (when present)."""
    d = pred / "depth"
    if not d.is_dir():
        return {}
    tot = []
    for p in d.rglob("*.json"):
        try:
            t = json.loads(p.read_text()).get("timings", {})
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(t, dict) and isinstance(t.get("total"), (int, float)):
            tot.append(float(t["total"]))
    return {"seconds_per_view": float(np.mean(tot)), "num_views_timed": len(tot)} if tot else {}


def _depth_source(work: Path) -> str | None:
    """``murre`` / ``baseline`` from a murre work folder's ``run.json`` (None for other reconstructions)."""
    p = work / "run.json"
    if not p.is_file():
        return None
    try:
        return (json.loads(p.read_text()).get("summary") or {}).get("depth_source")
    except (OSError, json.JSONDecodeError):
        return None


def _average(bench: str, rows: list[dict], metric: str, paper, paper_cols: list[str], n_all: int) -> dict:
    ok = [r for r in rows if r["status"] == "ok"]
    keys = sorted({k for r in ok for k, v in r["metrics"].items() if isinstance(v, (int, float)) and not isinstance(v, bool)})
    metrics = {k: float(np.mean([r["metrics"][k] for r in ok if k in r["metrics"]])) for k in keys} if ok else {}
    full = len(ok) == n_all and n_all == len(paper.cells)
    pap, note = {}, ""
    for m in paper_cols:
        if full:
            pap[m] = paper.average.get(m)
        else:  # paper mean over the same scenes, when the paper gives them per scene
            vals = [r["paper"].get(m) for r in ok]
            pap[m] = float(np.mean(vals)) if vals and all(v is not None for v in vals) else None
    if not full:
        note = (f"Average over the {len(ok)} scored scene(s) of {len(paper.cells)}; paper columns are the mean of the "
                "paper's per-scene cells over the same scenes ('-' where the paper gives only an average).")
    return {"label": "Average", "metrics": metrics, "paper": pap, "num_scenes": len(ok), "note": note}


def evaluate(cfg, out_dir: Path | str | None = None, verbose: bool = True) -> dict:
    """Run (``cfg.run``) and score every scene of ``cfg.benchmark``; write the outputs to ``out_dir``
    (default ``cfg.out_dir``); return the result dict (also written as ``results.json``)."""
    try:
        cfg = evaluate_config(cfg, to_plain)
    except UsageError as e:
        raise EvaluationError(str(e)) from None
    bench = cfg["benchmark"]["name"]
    out_dir = Path(out_dir or cfg["out_dir"] or ".")
    out_dir.mkdir(parents=True, exist_ok=True)
    metric = cfg["benchmark"]["metric"]
    paper = paper_table(bench)
    paper_cols = [m for m in cfg["benchmark"]["paper_columns"] if m in paper.methods]
    specs = scene_specs(cfg)
    ctx: dict = {}
    rows = []
    t_start = time.perf_counter()
    for spec in specs:
        pred = prediction_path(cfg, spec)
        row = {"scene": spec.key, "label": spec.label, "prediction": str(pred),
               "paper": {m: paper.value(spec.label, m) for m in paper_cols}}
        t0 = time.perf_counter()
        stage = "reconstruction"
        try:
            if cfg["run"]:
                scene_dir = Path(cfg["scene_root"]) / spec.key
                prepare_scene(cfg, spec, scene_dir)
                rec = reconstruct_scene(cfg, scene_dir, pred)
                row["reconstruction_s"] = rec["seconds"]
                row["depth_source"] = rec["depth_source"]
            stage = "scoring"
            t0 = time.perf_counter()
            m = BENCHMARKS[bench]["score"](cfg, spec, pred, ctx)
            row["departures"] = list(m.pop("departures", None) or [])
            row["warnings"] = list(m.pop("warnings", None) or [])
            row["metrics"] = m
            row["status"] = "ok"
        except EvaluationError as e:
            if cfg["missing"] != "skip":
                raise
            row.update(status="failed" if stage == "reconstruction" else "missing", error=str(e), metrics=None)
        row["scoring_s"] = time.perf_counter() - t0
        work = pred if pred.is_dir() else pred.parent
        row["timing"] = _timing(work)
        if row.get("depth_source") is None:
            row["depth_source"] = _depth_source(work)
        rows.append(row)
        if verbose:
            v = (row.get("metrics") or {}).get(metric)
            name = f"{metric} ({cfg['benchmark']['unit']})" if cfg["benchmark"]["unit"] else metric
            print(f"[{bench}] {spec.label}: {name} = {v if v is None else round(v, 4)} ({row['status']})", flush=True)
            for w in row.get("warnings") or []:
                print(f"[{bench}] {spec.label}: warning: {w}", flush=True)

    times = [r["timing"]["seconds_per_view"] for r in rows if r.get("timing")]
    ab = cfg["ablation"] or {}
    variant = ab.get("variant")
    result = {
        "benchmark": bench, "metric": metric, "unit": cfg["benchmark"]["unit"],
        "higher_is_better": bool(cfg["benchmark"]["higher_is_better"]),
        "paper_source": f"murre_paper.tex {PAPER_TABLES[bench][1]} (data/benchmarks/{PAPER_TABLES[bench][0]})",
        "paper_columns": paper_cols,
        "scenes": rows,
        "average": _average(bench, rows, metric, paper, paper_cols, len(specs)),
        "open_choices": open_choices(cfg),
        "departures": config_departures(cfg) + _scene_departures(rows, sum(r["status"] == "ok" for r in rows)),
        "protocol": cfg["benchmark"]["protocol"],
        "geometry": cfg["benchmark"]["geometry"],
        "run": bool(cfg["run"]),
        "recon_overrides": recon_overrides(cfg) if cfg["run"] else [],
        "variant": variant,
        "variant_settings": dotted((ab.get("variants") or {}).get(variant)) if variant else {},
        "timing": {"seconds_per_view": float(np.mean(times))} if times else {},
        "depth_sources": sorted({r["depth_source"] for r in rows if r.get("depth_source")}),
        "seed": cfg["seed"],
        "wall_s": time.perf_counter() - t_start,
    }
    (out_dir / "results.json").write_text(json.dumps(result, indent=2, default=_json_default))
    paths = write_benchmark_tables(result, out_dir)
    if cfg["plots"]:
        paths["bars"] = scene_bar_chart(result, out_dir / f"{bench}_bars.png")
        if ctx.get("errors"):
            paths["hist"] = error_histogram(ctx["errors"], out_dir / f"{bench}_errors.png",
                                            unit=cfg["benchmark"]["unit"])
    result["outputs"] = {k: str(v) for k, v in paths.items()}
    if verbose:
        print(text_report(result), flush=True)
        print(f"written: {', '.join(str(v) for v in paths.values())}", flush=True)
    return result


def merge_results(results: list[dict]) -> dict:
    """One benchmark result from the results of sweep jobs that each scored some scenes of the same benchmark
    (and variant), e.g. ``scripts/evaluate.py -m scenes=a,b,c`` with one scene per job: the scene rows in job
    order, the average and the per-scene departures recomputed over all of them (as one run would)."""
    if not results:
        raise EvaluationError("no results to merge")
    first = results[0]
    bench = first["benchmark"]
    for r in results[1:]:
        if (r["benchmark"], r.get("variant"), r["metric"]) != (bench, first.get("variant"), first["metric"]):
            raise EvaluationError(f"{r.get('_path', '?')}: cannot merge {r['benchmark']}/{r.get('variant')} with "
                                  f"{bench}/{first.get('variant')}")
    rows = [row for r in results for row in r["scenes"]]
    labels = [row["label"] for row in rows]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise EvaluationError(f"scene(s) {', '.join(dup)} scored by more than one job of the sweep")
    paper = paper_table(bench)
    cols = list(first.get("paper_columns") or [])
    n_ok = sum(r["status"] == "ok" for r in rows)
    times = [row["timing"]["seconds_per_view"] for row in rows if (row.get("timing") or {}).get("seconds_per_view")]
    merged = {k: v for k, v in first.items() if not k.startswith("_")}
    merged.update(
        scenes=rows,
        average=_average(bench, rows, first["metric"], paper, cols, len(rows)),
        departures=[d for d in first.get("departures") or [] if d.get("key") is not None] + _scene_departures(rows, n_ok),
        timing={"seconds_per_view": float(np.mean(times))} if times else {},
        depth_sources=sorted({row["depth_source"] for row in rows if row.get("depth_source")}),
        wall_s=float(sum(r.get("wall_s", 0.0) for r in results)),
        merged_jobs=[r.get("_path") for r in results],
    )
    merged.pop("outputs", None)
    return merged


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
