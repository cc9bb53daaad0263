"""Datasets over shards, the paper's training protocol, evaluation and reports."""
