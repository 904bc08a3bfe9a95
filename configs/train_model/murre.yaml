# @package model
# Continue from a Murre checkpoint folder (e.g. one written by scripts/export_pipeline.py).
_target_: murre.training.components.from_murre
path: ${oc.env:MURRE_CHECKPOINT,null}   # or model.path=...
