# The settings behind the benchmark's best numbers: the `default` bench profile's NVSM settings
# (nvsm/configs/bench/default.yaml; results in docs/results-bench-default.md). Use with
#   nvsm train --preset recommended --data DATA --category CAT --shots 7 --out RUN
# NVSM starts from a model trained on the labels alone (300 steps) and matches with its features in
# round 1; the first round's ImageNet maps (for --initial-features imagenet) are the trunk's
# stride-16 and -32 ones, which match the rendered aeroplanes and boats about twice as well as the
# library default (8, 16) (docs/method.md).
method: nvsm
nvsm:
  steps_per_round: 100
  imagenet_strides: [16, 32]
  warmup_steps: 300
  initial_features: model
