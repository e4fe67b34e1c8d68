# SAM 3D Objects (GPU, gated checkpoints; optional extra `.[sam3d]`).
_target_: stages.backbones.gpu.Sam3dSpec
name: sam3d
weights: null          # path to the SAM 3D checkpoint folder (pipeline.yaml + ckpts)
device: cuda
batch_size: 1
grid_resolution: 64
attention_layer: 9
fingerprint: null       # filled in before any work: what cache keys read
