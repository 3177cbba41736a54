"""Pairs: which views go together (selection), their labels, and the pair stage that shards them."""
from datagen.pairs.stage import pair_dataset

__all__ = ["pair_dataset"]
