# Euler sampler in SAM 3D's convention (t = 0 noise, t = 1 data) on its rescaled time grid.
steps: 200
rescale_t: 3.0
cfg_strength: 2.0          # chosen on validation objects: prior CD 19.8 against 21.0 at 1.0 (docs/guidance.md)
cfg_interval: [0.0, 0.5]   # CFG active for t in this interval (SAM 3D: [0, 500] in t x 1000)
checkpoints: 10           # guided trajectories: states saved at every tenth of the steps and at the end, so a run sharing
                           # the first steps (another weight schedule, final projection) resumes there; 0 = off (stages/methods/resume.py)
ensemble: 1                # samples per object from independent noises, decoded as their mean occupancy probability (every
                           # method alike); 1 = the paper's single sample. 4 measured in docs/guidance.md (ensembles)
