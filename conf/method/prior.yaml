# The backbone alone, conditioned on the first selected view (image + mask, no pointmap).
_target_: stages.methods.prior.Prior
name: prior
