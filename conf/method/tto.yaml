# Test-time optimisation: the prior's sample optimised against the guidance energy (Adam), no flow.
_target_: stages.methods.tto.TTO
name: tto
steps: 300
lr: 0.02
