# Ray-consistent guidance: v' = lambda_v v - lambda_g * schedule(t) * grad_{x_t} J(decode(x_t + (1 - t) v)).
lambda_g: 64.0             # measured on validation objects with the embedded backbone (README)
lambda_f: 2.0              # weight of the free-space term
lambda_v: 1.0
schedule: cooldown         # constant | cooldown | posterior | linear_decay | cosine_decay
cooldown_start: 0.7        # fraction of time after which the weight decays (cooldown)
cooldown_shape: linear     # linear | cosine
cooldown_end: 0.0
posterior_max: 10.0        # clip of (1 - t) / t for the posterior schedule
reduction: per_ray         # sum | mean | per_ray (see README: which one the lambdas refer to)
terms: both                # both | occupancy | free
through_network: true      # gradient through the velocity network (paper) or skip its Jacobian
normalize_grad: false      # rescale the gradient to the velocity's norm
background_rays: false     # rays that see no surface as free-space evidence
free_margin: 1.0           # voxels before the surface point not claimed free (0 = the paper's likelihood; README)
