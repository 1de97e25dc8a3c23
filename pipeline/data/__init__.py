"""The dataset: Phase 1's MCAP shards and their manifest (read, validate, export), and the collection
that writes them."""
