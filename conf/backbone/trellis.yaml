# TRELLIS-image-large's sparse-structure stage (GPU; docs/gpu.md says how to install it).
# Its time runs the other way (t = 1 noise) and its CFG interval is in its own time: converted in stages/backbones/trellis.
_target_: stages.backbones.gpu.TrellisSpec
name: trellis
weights: null           # the TRELLIS-image-large folder (pipeline.json, ckpts/ss_flow_img_dit_L_16l8_fp16.*, ckpts/ss_dec_conv3d_16l8_fp16.*)
device: cuda
dtype: float16          # float16 (its checkpoints') | bfloat16 | float32; float16 needs CUDA
dinov2_repo: facebookresearch/dinov2   # torch.hub source of the DINOv2 image encoder pipeline.json names
batch_size: 1
energy_chunk: 0       # objects per decoder + energy pass of a guided step (0 = the whole batch)
energy_kernel: auto   # auto | compiled | torch: the compiled energy runs on CPU logits only
grid_resolution: 64
attention_layer: 9
tiny_test_model: false  # tests only: a tiny random instance of the upstream classes (grid 32, 2 layers)
fingerprint: null       # filled in before any work: what cache keys read
