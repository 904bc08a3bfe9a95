# Benchmark harness (docs/evaluation.md):
#   python scripts/evaluate.py benchmark=<dtu|replica|scannet|waymo> data_root=DIR [run=true|false]
# run=false scores reconstructions already on disk (pred); run=true first builds a murre scene folder per
# benchmark scene (selected views + known cameras) under scene_root and runs murre.reconstruct on it.
# Ablations (Hydra multirun): add ablation=<speed|conditioning|sfm> (configs/ablation/).
# Schema and defaults: murre.benchmarks.config (EvaluateOptions, registered as evaluate_schema; each benchmark's
# protocol is its dataclass, registered as benchmark/<name>: DtuBenchmark, ReplicaBenchmark, ...); this file holds
# only what differs.  Paths given on the command line (data_root, gt_root, pred, ...) are taken verbatim.
# pred is a template; quote it on the command line: 'pred="/recons/{scene}.ply"'.
defaults:
  - evaluate_schema
  - benchmark: dtu
  - _self_
  - ablation: null

scene_root: ${hydra:runtime.cwd}/work_dirs/eval/${benchmark.name}   # murre scene folders <scene_root>/<scene>
out_dir: ${hydra:runtime.output_dir}   # tables (CSV, Markdown), results.json, plots

recon:
  settings:                 # the knobs ablations set, under configs/reconstruct.yaml's own keys; null = its default
    model:
      checkpoint: ${oc.env:MURRE_CHECKPOINT,null}
      num_inference_steps: null
      ensemble_size: null
      alignment: null
      scheduler: null
      processing_resolution: null
    conditioning:
      knn_k: null
      use_distance: null
    sfm:
      matcher: null

hydra:
  run:
    dir: outputs/eval_${benchmark.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/eval_${benchmark.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  callbacks:
    benchmark_table:       # a sweep over scenes (-m scenes=a,b,c; any launcher) ends with one merged table
      _target_: murre.benchmarks.hydra_callbacks.BenchmarkTable
      plots: ${plots}
