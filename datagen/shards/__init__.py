"""Shards: the tar format, the dataset layout and its manifests, and the tools that check or export them."""
