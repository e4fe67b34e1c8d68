# high observability: 5 randomly chosen view(s), nested inside the higher levels (paper, "Benchmark").
name: high
num_views: 5
