# The paper's table 1 protocol on PASCAL3D+ (convert it first: nvsm data pascal3d --root ... --out data/pascal3d).
# Meant for a GPU; the paper's ResNet-50 needs its torchvision weights (internet or a cached copy).
name: paper-pascal3d
data: data/pascal3d
methods: [spec, gene, nemo, nvsm]
categories: [aeroplane, bicycle, boat, bus, car, motorbike]
shots: [7, 20, 50]
seeds: [0]
device: cuda
backbone: resnet50
nemo: {epochs: 800, batch_size: 32}
final_passes: 60000  # image passes of NeMo's final training under the pseudo-label protocol
nvsm: {steps_per_round: 400}
classifier: {steps: 2000, batch_size: 32}
