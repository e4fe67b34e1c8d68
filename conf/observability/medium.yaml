# medium observability: 2 randomly chosen view(s), nested inside the higher levels (paper, "Benchmark").
name: medium
num_views: 2
