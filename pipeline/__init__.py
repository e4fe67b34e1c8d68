"""obsguide plumbing: Hydra entry point, stage runner, cache, tracking, report, benchmark."""
