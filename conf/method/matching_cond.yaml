# "+ matching 3D cond.": the first view's partial observation passed as the pointmap conditioning.
_target_: stages.methods.prior.MatchingCond
name: matching_cond
