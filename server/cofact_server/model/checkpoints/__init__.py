"""Checkpoints: loading and verifying, hub ids, key maps, tokenizers; the bundled ones as data."""
