"""Predict Murre depth for every view of a scene (resumable; see murre/depth/predict.py for the files).

Images come from the SfM stage's pinhole/undistorted image folder (``murre.sfm.load_sfm(work_dir)``),
per-view points from ``WORK/sparse/<name>.npz``.  ``--image-dir`` skips the SfM lookup: the views are then
the ``.npz`` files under ``WORK/sparse``.

A view is skipped only when its depth was written by the same checkpoint (its files' sizes and mtimes)
with the same settings; anything else is recomputed.  A prediction with NaN/inf values (corrupt weights)
stops the run with an error naming the checkpoint, before that batch is written (exit code 2).

Example:
    python scripts/predict_depth.py /data/scene --checkpoint /models/murre --num-inference-steps 10 --ensemble-size 5

The model flags are the keys of the model group of scripts/reconstruct.py (configs/model/murre.yaml:
``--num-inference-steps`` is ``model.num_inference_steps``), with its defaults, and the model is built by
the same ``murre.depth.predict.pipeline_from_config``; ``--max-resolution`` is ``depth.max_resolution``.

Across processes and nodes (one per GPU; the views are split with accelerate's state, each process writes
its own views, finished views are skipped on a rerun):
    accelerate launch --multi_gpu --num_processes 8 scripts/predict_depth.py /data/scene --checkpoint /models/murre
    torchrun --nproc-per-node 8 scripts/predict_depth.py /data/scene --checkpoint /models/murre
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _views_from_sfm(work_dir: Path) -> tuple[Path, list[str]]:
    try:
        from murre.sfm import load_sfm
    except ImportError as e:
        raise SystemExit(f"error: murre.sfm.load_sfm is not available ({e}); run the SfM stage or pass --image-dir")
    from murre.scene import views_from_reconstruction

    try:
        res = load_sfm(work_dir)
        return Path(res.image_dir), [v.name for v in views_from_reconstruction(res.reconstruction)]
    except ValueError as e:  # SfmError / SceneError: one-line messages
        raise SystemExit(f"error: {e}")


def _views_from_sparse(work_dir: Path) -> list[str]:
    root = work_dir / "sparse"
    if not root.is_dir():
        raise SystemExit(f"error: {root}: no sparse points folder (run the sparse-depth stage first)")
    return sorted(p.relative_to(root).as_posix()[:-len(".npz")] for p in root.rglob("*.npz")
                  if not p.name.startswith("."))


MODEL_HELP = {
    "checkpoint": "Murre checkpoint folder (default $MURRE_CHECKPOINT)",
    "num_inference_steps": "denoising steps (default: the checkpoint's)",
    "ensemble_size": "ensemble members per view (default: the checkpoint's)",
    "processing_resolution": "longest edge; 0 = native (default: the checkpoint's)",
    "batch_size": "(view, member) items per UNet/VAE call (default: ensemble_size)",
    "views_per_batch": "views loaded and predicted together",
}


def _value(s: str):
    """A flag's value as YAML reads it (as a Hydra override would): 10 -> int, null -> None, true -> bool."""
    import yaml

    try:
        return yaml.safe_load(s)
    except yaml.YAMLError:
        return s


def model_defaults() -> dict:
    """The model group of reconstruct's config (configs/model/murre.yaml): the keys and defaults of the
    model flags, so this script and the depth stage of scripts/reconstruct.py share one schema."""
    from dataclasses import asdict

    from murre.reconstruct import load_config, options_from_config

    return asdict(options_from_config(load_config(["scene=/"])).model)


def main(argv: list[str] | None = None) -> int:
    from murre.reconstruct import DepthOptions

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene_dir", type=Path, help="scene folder")
    ap.add_argument("--work-dir", type=Path, help="work folder (default SCENE_DIR/murre)")
    ap.add_argument("--image-dir", type=Path, help="images folder instead of the SfM stage's")
    ap.add_argument("--names", nargs="+", help="only these views")
    g = ap.add_argument_group("model (the keys of configs/model/murre.yaml, reconstruct's model.*; same defaults)")
    defaults = model_defaults()
    for key, default in defaults.items():
        g.add_argument(f"--{key.replace('_', '-')}", dest=key, type=_value, default=default,
                       help=MODEL_HELP.get(key, f"model.{key} (default: {default})"))
    ap.add_argument("--max-resolution", type=int, default=DepthOptions().max_resolution,
                    help="depth.max_resolution: longer side of the depth maps; larger images are downscaled first "
                         "(0: full size)")
    ap.add_argument("--max-depth", type=float, default=None,
                    help="conditioning.max_depth: clip the sparse depth here before normalisation (SfM units)")
    ap.add_argument("--overwrite", action="store_true", help="recompute finished views")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--barrier-timeout-s", type=float, default=DepthOptions().barrier_timeout_s,
                    help="depth.barrier_timeout_s: under a launcher: how long a process waits for the others at a meeting point (s)")
    args = ap.parse_args(argv)
    model = {k: getattr(args, k) for k in defaults}
    if not args.barrier_timeout_s > 0:
        ap.error(f"--barrier-timeout-s must be > 0, got {args.barrier_timeout_s:g}")

    if model["checkpoint"] is None:
        ap.error("--checkpoint is required (or set MURRE_CHECKPOINT)")
    args.checkpoint = model["checkpoint"] = Path(str(model["checkpoint"]))
    from murre.core.errors import UsageError
    from murre.depth.predict import check_checkpoint

    try:  # before anything else: a missing or broken checkpoint is found at once
        check_checkpoint(args.checkpoint)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    work_dir = args.work_dir or args.scene_dir / "murre"
    if args.image_dir is not None:
        image_dir, names = args.image_dir, _views_from_sparse(work_dir)
    else:
        image_dir, names = _views_from_sfm(work_dir)
    if args.names:
        unknown = sorted(set(args.names) - set(names))
        if unknown:
            raise SystemExit(f"error: unknown view names: {', '.join(unknown)} (not in {work_dir / 'sparse'})")
        names = [n for n in names if n in set(args.names)]
    if not names:
        raise SystemExit(f"error: no views to predict in {work_dir}")

    from murre.depth.distributed import GroupError, view_group

    # under a launcher the ranks meet twice (views listed, views written); a rank's error reaches the others
    group = view_group(args.barrier_timeout_s, steps=2, timeout_key="--barrier-timeout-s")
    if group is None:
        return _predict(args, model, None, work_dir, image_dir, names)
    try:
        with group.guard():
            return _predict(args, model, group, work_dir, image_dir, names)
    except GroupError as e:  # another process failed or was lost
        print(f"error: {e}", file=sys.stderr)
        return 2


def _predict(args, model: dict, group, work_dir: Path, image_dir: Path, names: list[str]) -> int:
    from murre.core.errors import UsageError
    from murre.depth.model.loading import CheckpointError
    from murre.depth.predict import is_finished, pipeline_from_config, predict_scene, scene_fingerprint

    all_names = list(names)
    if group is not None and group.device is not None and str(model["device"]) in ("auto", "cuda"):
        model["device"] = group.device  # cuda:<local rank>
    try:  # the model as the depth stage of reconstruct builds it (one code path, one set of knobs)
        pipe, kwargs = pipeline_from_config(model)
    except (CheckpointError, ValueError) as e:
        raise SystemExit(f"error: {e}")
    seed, views_per_batch = int(model["seed"]), int(model["views_per_batch"])
    clip = {} if args.max_depth is None else {"max_depth": args.max_depth}
    fp = scene_fingerprint(pipe, args.checkpoint, seed=seed, max_resolution=args.max_resolution, **kwargs, **clip)
    if group is not None:
        # every rank lists the views unfinished for this source before any rank writes one, then takes its share
        todo = [n for n in names if args.overwrite or not is_finished(work_dir, n, fp)]
        group.barrier("views listed")
        names = group.split(todo)
    try:
        summary = predict_scene(pipe, work_dir, image_dir, names, views_per_batch=views_per_batch,
                                overwrite=args.overwrite, seed=seed, progress=not args.quiet,
                                checkpoint=args.checkpoint, max_resolution=args.max_resolution, log=print,
                                conditioning=clip, **kwargs)
    except UsageError as e:  # non-finite predictions, unwritable outputs, truncated images
        print(f"error: {e}", file=sys.stderr)
        if group is not None:
            group.fail(e)  # the other processes stop at their next meeting point
        return 2
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}")
    if summary.capped:
        print(f"[depth] {len(summary.capped)} view(s) larger than max_resolution={args.max_resolution} px: depth at "
              f"the capped size (e.g. {summary.capped[0]})")
    if group is not None:
        print(f"[rank {group.rank}/{group.world}] predicted {len(summary.predicted)} view(s)", flush=True)
        group.barrier("views written")  # every rank's views are written
        if not group.is_main:
            return 0
        done = sum(is_finished(work_dir, n, fp) for n in all_names)
        print(f"{done} of {len(all_names)} view(s) finished across {group.world} processes; depth in {work_dir / 'depth'}")
        return 0 if done == len(all_names) else 1
    print(f"predicted {len(summary.predicted)} view(s), skipped {len(summary.skipped)} finished with this "
          f"checkpoint and settings; depth in {work_dir / 'depth'}")
    return 0


if __name__ == "__main__":
    from murre.core import signals

    with signals.cli("finished views are kept; rerun to resume"):
        sys.exit(main())
