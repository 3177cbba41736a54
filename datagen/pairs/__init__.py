"""Pairs: which views go together, their labels, and the pair stage that writes them.

    options     PairParams: every pairing option, parsed and checked
    split       the held-out scenes (the test split)
    candidates  a unit's views' ids as numbers and the candidate pairs it draws
    cells       the spatial partition into units (cells, halos)
    cuts        which candidates are kept (the overlap mix, --test-pairs) and the order key
    labels      label rows of candidates, a window at a time
    work        the stage's work files (Arrow IPC in DIR/pairs.work)
    units       the stage's work units (scan, partition, draw, shuffle); pair_views in memory
    outputs     the units that write pair shards and the parts of pairs.parquet
    stage       pair_dataset: the driver
    stats, preview   `datagen stats`, `datagen preview`

The pair schema (columns, ids, the shard plan, the parts) is datagen.shards.pairs.
"""
from datagen.pairs.stage import pair_dataset
from datagen.pairs.units import pair_views

__all__ = ["pair_dataset", "pair_views"]
