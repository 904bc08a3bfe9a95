# Murre depth model: murre.depth.predict.pipeline_from_config(cfg) -> (MurrePipeline, predict kwargs).
# null = the checkpoint's stored default (model_index.json; the release: 10 DDIM steps, ensemble 5).
checkpoint: ${oc.env:MURRE_CHECKPOINT,null}   # local checkpoint folder (never downloaded)
device: auto            # auto (cuda > mps > cpu) | cpu | cuda | cuda:N | mps
dtype: auto             # auto: bf16 + channels-last on AMX CPUs (else fp32), bf16/fp16 on CUDA | fp32 | bf16 | fp16
channels_last: null     # null = auto
scheduler: null         # null = checkpoint's | ddim | lcm (LCM-distilled checkpoints, 1-4 steps)
num_inference_steps: null
ensemble_size: null
processing_resolution: null   # longest edge; 0 = native
match_input_resolution: true
alignment: null         # ransac | least_squares | none
max_depth: null         # clip sparse depth before normalisation (SfM units)
batch_size: null        # (view, member) items per UNet/VAE call; null = ensemble_size
views_per_batch: 4      # views predicted together by predict_scene
seed: 0
