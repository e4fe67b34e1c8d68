# "+ matching 3D cond.": the first view's partial observation passed as the pointmap conditioning.
name: matching_cond
guided: false
pointmap: true
multiview: false
init: noise
