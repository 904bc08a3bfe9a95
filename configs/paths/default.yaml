# Where things are.  Environment variables override the defaults (nothing is ever downloaded).
root_dir: ${murre_root:}
data_dir: ${oc.env:MURRE_DATA_DIR,${paths.root_dir}/outputs/data}   # caches, prepared data, synthetic scenes
prepared_dir: ${paths.data_dir}/prepared                             # per-scene SfM work folders
cache_dir: ${paths.data_dir}/cache                                   # e.g. fitted stand-in VAEs
hypersim: ${oc.env:HYPERSIM_ROOT,${paths.data_dir}/hypersim}         # folder with the ai_VVV_NNN scenes
kenburns: ${oc.env:KENBURNS_ROOT,${paths.data_dir}/kenburns}         # unpacked <scene>-<mode>[-depth] folders
scenes: ${oc.env:MURRE_SCENES,${paths.data_dir}/scenes}              # murre scene folders
sd2: ${oc.env:SD2_PATH,${paths.data_dir}/stable-diffusion-2}         # a local Stable Diffusion 2 folder
splits_dir: ${paths.root_dir}/data/splits
log_dir: ${paths.root_dir}/outputs
output_dir: ${hydra:runtime.output_dir}
