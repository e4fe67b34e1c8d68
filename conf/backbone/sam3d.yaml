# SAM 3D Objects (GPU, gated checkpoints; optional extra `.[sam3d]`).
name: sam3d
weights: null          # path to the SAM 3D checkpoint folder (pipeline.yaml + ckpts)
device: cuda
batch_size: 1
grid_resolution: 64
attention_layer: 9
fingerprint: null       # filled in by the runner from the weights (file content hash): what the cache keys read, never the path
