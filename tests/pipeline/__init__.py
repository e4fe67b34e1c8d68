"""Tests of the pipeline plumbing: stage declarations, the cache, MLflow tracking."""
