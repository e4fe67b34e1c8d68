# Ray-consistent guidance: v' = lambda_v v - lambda_g * schedule(t) * grad_{x_t} J(decode(x_t + (1 - t) v)).
lambda_g: 2048.0           # chosen on validation objects (dataset.base_seed=1), docs/guidance.md
lambda_f: 1.0              # weight of the free-space term
lambda_v: 1.0
schedule: cooldown         # one of `schedules` below
cooldown_start: 0.7        # fraction of time after which the weight decays (cooldown)
cooldown_shape: linear     # linear | cosine | step
cooldown_end: 0.0
posterior_max: 10.0        # clip of (1 - t) / t for the posterior schedule
reduction: per_ray         # sum | mean | per_ray (docs/guidance.md: which one the lambdas refer to)
terms: both                # both | occupancy | free
through_network: false     # gradient through the velocity network (the paper's option) or skip its Jacobian
inner_steps: 1             # gradient steps per sampling step sharing lambda_g(t) (Jacobian-free only)
final_steps: 20            # plain gradient steps on the final latent against the energy (final projection)
final_lr: 100.0            # their step size
fill_hidden: 2.0           # decode: fill enclosed free space no ray saw, at least this many voxels from the seen free space (0 = off; stages/guidance/hidden.py)
fill_enclosure: 5          # ... bounded by the sample's occupancy in at least this many of the 6 axis directions
fill_min_views: 3          # ... only when the rays come from at least this many camera centres (visual-hull argument)
fill_closed: false         # decode: also fill free space the sample seals off completely and no ray saw, at any number of views
normalize_grad: false      # rescale the gradient to the velocity's norm
background_rays: true      # sub-voxel likelihood: rays that saw no surface add free space
free_margin: 1.0           # voxel likelihood: voxels before the surface point not claimed free (0 = the paper's)
likelihood: subvoxel       # one of `likelihoods` below: subvoxel (default) | voxel (the paper's)
# The weight schedules lambda_g(t) by name (each class documents its fields).
schedules:
  constant: {_target_: stages.guidance.schedules.Constant}
  cooldown: {_target_: stages.guidance.schedules.Cooldown, start: '${...cooldown_start}', shape: '${...cooldown_shape}',
             end_value: '${...cooldown_end}'}
  posterior: {_target_: stages.guidance.schedules.Posterior, max_value: '${...posterior_max}'}
  linear_decay: {_target_: stages.guidance.schedules.LinearDecay}
  cosine_decay: {_target_: stages.guidance.schedules.CosineDecay}
# The observation likelihoods by name (stages/guidance/likelihoods.py documents their fields).
likelihoods:
  voxel: {_target_: stages.guidance.likelihoods.VoxelLikelihood, free_margin: '${...free_margin}', background: false}
  subvoxel: {_target_: stages.guidance.likelihoods.SubvoxelLikelihood, upsample: 2, surface_depth: 0.25,
             free_band: 1.25, background: '${...background_rays}'}
