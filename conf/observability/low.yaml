# low observability: 1 randomly chosen view(s), nested inside the higher levels (paper, "Benchmark").
name: low
num_views: 1
