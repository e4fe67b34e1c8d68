# TRELLIS image-large (GPU; optional extra). Its time runs the other way: converted in the adapter.
name: trellis
weights: null
device: cuda
batch_size: 1
grid_resolution: 64
attention_layer: 9
fingerprint: null       # filled in by the runner from the weights (file content hash): what the cache keys read, never the path
