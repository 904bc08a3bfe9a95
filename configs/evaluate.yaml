# Benchmark harness (docs/evaluation.md):
#   python scripts/evaluate.py benchmark=<dtu|replica|scannet|waymo> data_root=DIR [run=true|false]
# run=false scores reconstructions already on disk (pred); run=true first builds a murre scene folder per
# benchmark scene (selected views + known cameras) under scene_root and runs murre.reconstruct on it.
# Ablations (Hydra multirun): add ablation=<speed|conditioning|sfm> (configs/ablation/).
defaults:
  - benchmark: dtu
  - _self_
  - ablation: null

data_root: ???              # the benchmark's dataset folder (layouts: docs/evaluation.md)
gt_root: null               # ground truth when stored apart (DTU: the official "MVS Data" folder); null = benchmark.default_gt_root
run: false                  # true: prepare + reconstruct every scene before scoring
scene_root: ${hydra:runtime.cwd}/work_dirs/eval/${benchmark.name}   # murre scene folders <scene_root>/<scene>
work_name: murre            # the reconstruction's work folder inside a scene folder
# Where a scene's reconstruction is read from (a folder with mesh.ply / points.ply / depth/, or a geometry file):
#   pred (a template; fields {scene_root} {scene} {work_name} {data_root} {benchmark} {label} {pred_root};
#   quote it on the command line: 'pred="/recons/{scene}.ply"'), else <pred_root>/<scene>, else
#   <scene_root>/<scene>/<work_name> (where run=true writes).
pred: null
pred_root: null
scenes: null                # subset of benchmark.scenes (list or "a,b"); null = all
seed: 0                     # every random sampling is seeded from this
out_dir: ${hydra:runtime.output_dir}   # tables (CSV, Markdown), results.json, plots
plots: true
missing: error              # error | skip: a scene without a reconstruction stops the run or is reported as missing
collect: null               # a sweep folder: only (re)write its ablation table

recon:                      # run=true: how the reconstruction (murre.reconstruct / scripts/reconstruct.py) is called
  mode: api                 # api (murre.reconstruct.reconstruct, in this process) | subprocess (scripts/reconstruct.py)
  script: scripts/reconstruct.py
  scene_key: scene          # override naming the scene folder
  work_key: work_dir        # override naming the work (output) folder
  stream_output: true       # show the reconstruction's log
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
  overrides: []             # extra raw overrides of configs/reconstruct.yaml (e.g. [report.enabled=false])

ablation: null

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
