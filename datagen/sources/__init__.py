"""Sources: panorama catalogs, panorama decoding and the procedural world."""
