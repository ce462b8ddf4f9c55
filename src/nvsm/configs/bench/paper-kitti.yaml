# The paper's table 2 protocol on KITTI cars (convert first: nvsm data kitti --root ... --out data/kitti).
# Meant for a GPU; occlusion levels are KITTI's (0 fully visible, 1 partly, 2 largely occluded).
name: paper-kitti
data: data/kitti
methods: [spec, nemo, nvsm]
categories: [car]
shots: [7, 20, 50]
seeds: [0]
device: cuda
backbone: resnet50
nemo: {epochs: 800, batch_size: 32}
final_passes: 60000  # image passes of NeMo's final training under the pseudo-label protocol
nvsm: {steps_per_round: 400}
classifier: {steps: 2000, batch_size: 32}
