# DDP on CPU with the gloo backend (tests: 2 processes); a short collective timeout so a hung rank fails fast.
defaults:
  - default
devices: 2
strategy:
  _target_: murre.training.config.ddp_strategy
  backend: gloo
  timeout_s: 120
