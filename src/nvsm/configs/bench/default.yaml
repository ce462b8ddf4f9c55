# The paper's comparison on the rendered benchmark: all categories, 7/20/50 labels, 3 seeds.
# Hours on a CPU (resumable: re-run the same command to continue).
name: default
data: data/synth
build_data: true
methods: [spec, gene, nemo, nvsm]
categories: [car, aeroplane, boat]
shots: [7, 20, 50]
seeds: [0, 1, 2]
tau: 0.9
parallel: 1
nemo: {epochs: 300, final_passes: 8000}
nvsm: {steps_per_round: 100}
classifier: {steps: 300}
