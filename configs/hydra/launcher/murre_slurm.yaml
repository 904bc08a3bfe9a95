# One SLURM job per sweep job (hydra-submitit-launcher), e.g. one benchmark scene per job:
#   python scripts/evaluate.py -m benchmark=dtu data_root=/data/DTU run=true scenes=scan24,scan37,scan40 \
#     hydra/launcher=murre_slurm hydra.launcher.partition=gpu
# The plugin's own `hydra/launcher=submitit_slurm` works too (its defaults: 60 min, no GPU request, 1 node, 1 task,
# SIGUSR2 120 s before the time limit: the reconstruction resumes when resubmitted).
# Every key of the plugin's SlurmQueueConf can be overridden: hydra.launcher.<key>=... (partition, account, qos,
# constraint, setup: shell lines run before the job, e.g. ["module load cuda/12.1", "source .venv/bin/activate"]).
defaults:
  - submitit_slurm

timeout_min: 240          # a DTU/Replica scene at ~12 s per view on one GPU, plus SfM and fusion
gpus_per_node: 1
cpus_per_task: 8          # SfM feature extraction/matching and the TSDF run on CPU threads
mem_gb: 64
name: murre_${benchmark.name}
max_num_timeout: 3        # requeue a timed-out job up to 3 times (stages are cached, depth resumes per view)
array_parallelism: 64     # jobs of the array running at once
