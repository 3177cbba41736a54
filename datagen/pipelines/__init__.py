"""Pipelines: `datagen run` presets (the TOML files in the repository's pipelines/) and `datagen demo`."""
