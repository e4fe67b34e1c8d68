# The backbone alone, conditioned on the first selected view (image + mask, no pointmap).
name: prior
guided: false
pointmap: false
multiview: false
init: noise
