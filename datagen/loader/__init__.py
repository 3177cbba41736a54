"""The streaming training loader: pair shards -> shuffled, decoded, batched tensors."""
from datagen.loader.pairloader import PairLoader

__all__ = ["PairLoader"]
