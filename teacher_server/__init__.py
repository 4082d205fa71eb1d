"""Teacher side: the frozen model, the scoring engine, the batcher and the HTTP service."""
