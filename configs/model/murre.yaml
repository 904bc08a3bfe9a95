# Murre depth model: murre.depth.predict.pipeline_from_config -> (MurrePipeline, predict kwargs).
# Schema and defaults: murre.depth.options.ModelOptions (registered as model/default); null = the
# checkpoint's stored default (model_index.json; the release: 10 DDIM steps, ensemble 5, 768 px, RANSAC).
defaults:
  - default
  - _self_

checkpoint: ${oc.env:MURRE_CHECKPOINT,null}   # local checkpoint folder (never downloaded)
