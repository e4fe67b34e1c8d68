# SpaceControl: voxelise the partial observation, encode it (posterior mean), start sampling at
# tau0 from (1 - tau0) noise + tau0 z_ctrl and run the remaining steps (its defaults: 12 steps, start 6).
_target_: stages.methods.spacecontrol.SpaceControl
name: spacecontrol
steps: 12
start_index: 6
