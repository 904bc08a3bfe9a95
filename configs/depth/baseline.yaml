# Force the KNN-densified SfM depth baseline even when a checkpoint is configured.
defaults:
  - default
  - _self_
source: baseline
