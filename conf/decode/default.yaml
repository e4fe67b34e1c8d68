# Latent -> occupancy logits -> mesh (marching cubes) coloured from the conditioning view(s).
threshold: 0.0             # occupancy is logit > threshold
upsample: 1                # trilinear upsampling of logits before marching cubes
