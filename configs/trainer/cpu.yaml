# One CPU process: trainer/default.yaml as it is (accelerator cpu, 1 device).
defaults:
  - default
