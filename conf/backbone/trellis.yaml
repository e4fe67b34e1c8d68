# TRELLIS image-large (GPU; optional extra). Its time runs the other way: converted in the adapter.
name: trellis
weights: null
device: cuda
batch_size: 1
grid_resolution: 64
attention_layer: 9
