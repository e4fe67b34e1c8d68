# TRELLIS image-large (GPU; optional extra). Its time runs the other way: converted in the adapter.
_target_: stages.backbones.gpu.TrellisSpec
name: trellis
weights: null
device: cuda
batch_size: 1
grid_resolution: 64
attention_layer: 9
fingerprint: null       # filled in before any work: what cache keys read
