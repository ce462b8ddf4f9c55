# The quick comparison: car only, 7 and 20 labels, one seed; about an hour on 2 CPU cores.
name: small
data: data/synth
build_data: true
methods: [spec, nemo, nvsm]
categories: [car]
shots: [7, 20]
seeds: [0]
nemo: {epochs: 200}
final_passes: 4800  # image passes of NeMo's final training under the pseudo-label protocol
nvsm: {steps_per_round: 60}
classifier: {steps: 200}
