# Embedded default: the project's small SAM-3D-shaped model (weights shipped in the repo).
_target_: stages.backbones.tiny.backbone.TinySpec
name: tiny
weights: null          # default: stages/backbones/tiny/weights/tiny.safetensors
device: cpu
dtype: float32         # float32 | bfloat16 (autocast of the velocity network and decoder; refused without native bf16)
batch_size: 30         # objects sampled together
energy_chunk: 8        # objects per decoder + energy pass of a guided step, forward and backward together (0 = the whole batch; docs/benchmarks.md)
energy_kernel: auto    # auto | compiled | torch: the sub-voxel energy in one compiled pass on CPU (stages/guidance/lattice_kernel.py)
cpu_matmul: auto       # auto | onednn | blas: the velocity network's linear layers (2.2x torch's BLAS on AMD) and the VAE's 3D convolutions at every batch size through oneDNN on CPU (docs/benchmarks.md)
grid_resolution: 32
attention_layer: 2     # cross-attention layer read by the MV-SAM3D entropy weighting
fingerprint: null      # filled in from the weights' content before any work: what cache keys read, never the path
