# The paper's comparison on the rendered benchmark: all categories, 7/20/50 labels, 3 seeds.
# Hours on a CPU (resumable: re-run the same command to continue).
name: default
data: data/synth
build_data: true
methods: [spec, gene, nemo, nvsm]
categories: [car, aeroplane, boat]
shots: [7, 20, 50]
seeds: [0, 1, 2]
# Two runs at once, each with half the threads: more runs per hour on a CPU than one run with all of
# them (benchmarks/parallel_runs.py; docs/commands.md). `--parallel 1` to run them one by one.
parallel: 2
nemo: {epochs: 300}
# The first round matches with the trunk's stride-16 and -32 ImageNet maps: on the rendered aeroplanes
# and boats they match poses about twice as well as the library default (8, 16), on cars as well (docs/method.md).
# NVSM starts from a model trained on the labels alone (300 steps, as NeMo's training on the labels)
# and matches with its features in round 1: with the paper's ImageNet start its 20-label pseudo-labels
# on aeroplane were 49.6% right after round 1 and got worse every round (docs/method.md).
nvsm: {steps_per_round: 100, imagenet_strides: [16, 32], warmup_steps: 300, initial_features: model}
# Steps per category: Spec trains 300 per classifier, Gene (one classifier over the 3 categories) 900,
# so that it sees each labelled image as often (with 300 it underfitted: CHANGELOG.md, 2026-12-13).
classifier: {steps: 300}
