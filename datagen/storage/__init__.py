"""File access for outputs and inputs: local paths or fsspec URLs (s3://, gs://, memory://, ...).

Every stage reads and writes through here so that nothing is left half-written under a final name:
a local write goes to a temporary file beside the target, then os.replace; a write to S3 streams
as a multipart upload, to other object stores as one PUT (an object appears whole or not at all).
S3 endpoints come from the usual places: AWS_ENDPOINT_URL / AWS_ENDPOINT_URL_S3 (botocore), or
fsspec's config (e.g. FSSPEC_S3_ENDPOINT_URL); credentials from AWS_* variables or ~/.aws.

urls.py: what is local, how paths join; files.py: reads, atomic writes, listing, removal; uploads.py:
writes to object storage; paths.py: UrlPath; ranges.py: random-access byte ranges of many files
(RangeReader).
"""
import os  # noqa: F401  (tests patch os/tempfile calls through this module)
import tempfile  # noqa: F401

from datagen.storage.files import (LOCK_NAME, OBJECT_STORES, atomic_write, create_exclusive, exists, is_temporary,
                                   list_sizes, listdir, makedirs, open_read, open_stream, read_bytes, read_range, read_ranges,
                                   refuse_link, remove, remove_temporaries, remove_tree, size, write_bytes,
                                   write_text)
from datagen.storage.paths import UrlPath, path
from datagen.storage.ranges import RangeReader
from datagen.storage.urls import (NAME_MAX, check_name, check_output_path, check_relpath, filesystem, is_http,
                                  is_url, join, local_folder, local_path, name_problem, reason,
                                  relpath_problem)

__all__ = ["LOCK_NAME", "NAME_MAX", "OBJECT_STORES", "RangeReader", "UrlPath", "atomic_write", "check_name",
           "check_output_path", "check_relpath", "create_exclusive", "exists", "filesystem",
           "is_http", "is_temporary", "is_url", "join", "list_sizes", "listdir", "local_folder", "local_path",
           "makedirs", "name_problem", "open_read",
           "open_stream", "path", "read_bytes", "read_range", "read_ranges", "reason", "refuse_link", "relpath_problem",
           "remove", "remove_temporaries", "remove_tree", "size", "write_bytes", "write_text"]
