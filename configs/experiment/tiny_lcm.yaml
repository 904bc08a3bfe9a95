# @package _global_
# The LCM learning proof (docs/training.md section 11): python scripts/train.py experiment=tiny_lcm
# 1. the teacher: experiment=tiny_synthetic trained for a fixed number of steps (teacher.overrides), once,
#    cached under a fingerprint of its config and of its training samples (a change of the data or of the
#    conditioning code trains a new one); teacher.checkpoint=<run>/checkpoints/last.ckpt (or an exported
#    folder) uses an existing run instead;
# 2. distils it (murre.training.lcm.MurreLCMModule) for trainer.max_steps steps: consistency distillation
#    plus the teacher-output term (module.lcm.teacher_output, docs/training.md section 11; weight 0 = the
#    paper's pure LCM objective);
# 3. scores on the held-out scenes, same views and initial noise: the student in 1 LCM step, the teacher in
#    1 DDIM step, the teacher at its default steps and members, and the KNN-densified conditioning.
defaults:
  - override /train_model: murre     # model.path: the teacher folder from the teacher stage
  - override /module: lcm            # murre.training.config.LcmModuleOptions
  - override /teacher: default       # find or train the teacher first (murre.training.config.TeacherOptions)
  - override /distillation_report: default   # after training, score the student against it

task_name: tiny_lcm
threads: 1                 # as tiny_synthetic: the 2-core machine is shared

teacher:                   # (experiment: tiny_synthetic, its default)
  overrides: ["trainer.max_steps=350", "trainer.max_time=null", "vae_fit.max_seconds=null", "validate_before_training=false",
              "logger=csv"]
  cache_dir: ${paths.cache_dir}/teacher

data:                      # the teacher's data (experiment=tiny_synthetic)
  resolution: [48, 64]

trainer:
  max_steps: 150
  val_check_interval: 100000   # no intermediate validation: the report scores the final student
  log_every_n_steps: 20

module:
  prediction_type: v_prediction   # the teacher's (experiment=tiny_synthetic)
  lcm:
    num_ddim_timesteps: 10   # t_i = 99, 199, ..., 999: the teacher's 10-step DDIM grid
    # the student's 1-step output is also pulled towards the teacher's actual output (its defaults: DDIM
    # 10 steps x 5 members, median), precomputed on one augmentation draw of the first 80 training frames
    # (of 160; 80 and 150 steps keep the distillation under 20 minutes on 2 cores: docs/measurements/training.md); no GT
    teacher_output: {weight: 1.0, views: 80}
  optimizer: {lr: 2.0e-4}
  lr_scheduler: {warmup_steps: 25}
  inference: {ensemble_size: 1}   # the exported student: 1 LCM step (module/lcm's), 1 member
