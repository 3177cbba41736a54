"""The dataset layout: folder and file names, manifest kinds and schemas.

    DIR/dataset.json            parameters, seeds, counts, shard sha256s of every stage that ran
    DIR/panoramas.parquet       one row per input panorama (PANORAMA_SCHEMA)
    DIR/views/views-NNNNNN.tar  view shards: <view_id>.jpg + <view_id>.json
    DIR/parts/views-NNNNNN.parquet   the view rows of one render unit (merged into views.parquet)
    DIR/views.parquet           one row per view (VIEW_SCHEMA), with each JPEG's offset/size in its shard
                                and its crc32
    DIR/pairs/{train,test}-NNNNNN.tar   pair shards: <pair_id>.img1.jpg, .img2.jpg, .json
    DIR/pairs.parquet           one row per pair (labels, split, shard)

manifests/*.md describe the columns; FORMAT_VERSION (datagen/__init__.py) is stamped in every table.
"""
from __future__ import annotations

import pyarrow as pa

DATASET_JSON = "dataset.json"
VIEWS_DIR, PARTS_DIR, PAIRS_DIR = "views", "parts", "pairs"
VIEWS_PARQUET, PAIRS_PARQUET, PANORAMAS_PARQUET = "views.parquet", "pairs.parquet", "panoramas.parquet"
VIEWS_KIND, PAIRS_KIND, PANORAMAS_KIND = "views", "pairs", "panoramas"

VIEW_SCHEMA = pa.schema([
    ("view_id", pa.string()), ("pano_id", pa.string()), ("scene_id", pa.string()),
    ("yaw_deg", pa.float64()), ("pitch_deg", pa.float64()), ("roll_deg", pa.float64()),
    ("fov_deg", pa.float64()), ("width", pa.int32()), ("height", pa.int32()),
    ("shard", pa.string()), ("offset", pa.int64()), ("size", pa.int64()),
    ("heading_deg", pa.float64()), ("pano_pitch_deg", pa.float64()), ("pano_roll_deg", pa.float64()),
    ("world_yaw_deg", pa.float64()), ("east_m", pa.float64()), ("north_m", pa.float64()),
    ("up_m", pa.float64()), ("rotation", pa.list_(pa.float64())),
    ("crc32", pa.int64()),
    # -- the view's camera (datagen.cameras; manifests/views.md): lens model, intrinsics in OpenCV's
    # -- index convention, the model's parameters, the vertical fov, gravity (world down) in the camera
    ("camera_model", pa.string()), ("fx", pa.float64()), ("fy", pa.float64()), ("cx", pa.float64()),
    ("cy", pa.float64()), ("camera_params", pa.list_(pa.float64())), ("vfov_deg", pa.float64()),
    ("gravity", pa.list_(pa.float64())),
])
# Where a view's JPEG sits and its checksum (zlib.crc32 of its bytes): what a reader by offset checks.
VIEW_PLACE = ("shard", "offset", "size", "crc32")
# The per-view JSON member holds every other column (the place is not known inside the tar).
VIEW_JSON_FIELDS = [n for n in VIEW_SCHEMA.names if n not in VIEW_PLACE]
# What the pair stage requires of views.parquet.
VIEW_COLUMNS = ("view_id", "pano_id", "yaw_deg", "pitch_deg", "roll_deg", "shard", "offset", "size",
                "heading_deg", "world_yaw_deg", "east_m", "north_m", "up_m", "crc32")
# A view's camera, which the pair stage copies into each pair row (datagen.shards.pairs.CAMERA_COLUMNS)
# where views.parquet has it (a views table without it gives null cameras: the loader says so).
VIEW_CAMERA_COLUMNS = ("camera_model", "fx", "fy", "cx", "cy", "camera_params", "width", "height", "roll_deg",
                       "gravity")

PANORAMA_SCHEMA = pa.schema([
    ("pano_id", pa.string()), ("pano_key", pa.string()), ("scene_id", pa.string()),
    ("path", pa.string()), ("rel_path", pa.string()),
    ("east_m", pa.float64()), ("north_m", pa.float64()), ("up_m", pa.float64()),
    ("heading_deg", pa.float64()), ("pano_pitch_deg", pa.float64()), ("pano_roll_deg", pa.float64()),
    ("views", pa.int32()), ("shard", pa.string()), ("skipped", pa.string()), ("sha256", pa.string()),
])
SPLITS = ("train", "test")
PAIR_MEMBERS = ("img1.jpg", "img2.jpg", "json")
