# SAM 3D Objects' geometry stage (GPU, gated checkpoints; docs/gpu.md says how to install them).
# Its conventions (time x 1000 and d = 0, CFG units, pose latents) are converted in stages/backbones/sam3d.
_target_: stages.backbones.gpu.Sam3dSpec
name: sam3d
weights: null           # the release's checkpoints/hf folder (pipeline.yaml, ss_generator.yaml/.ckpt, ss_decoder.yaml/.ckpt)
device: cuda
dtype: float16          # float16 (the release's) | bfloat16 | float32; float16 needs CUDA
batch_size: 1
energy_chunk: 0       # objects per decoder + energy pass of a guided step (0 = the whole batch)
energy_kernel: auto   # auto | compiled | torch: the compiled energy runs on CPU logits only
grid_resolution: 64
attention_layer: 9      # cross-attention layer read by the MV-SAM3D entropy weighting (MV-SAM3D: 9)
tiny_test_model: false  # tests only: a tiny random instance of the upstream classes (grid 32, 2 layers)
fingerprint: null       # filled in before any work: what cache keys read
