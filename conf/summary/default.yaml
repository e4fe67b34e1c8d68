# Also sample, decode and score a baseline method for the same objects and noise (its metrics
# are logged and printed as prior_*; a run of that method itself reuses every entry).
prior_baseline: true
baseline: prior           # a method option (conf/method/<baseline>.yaml)
