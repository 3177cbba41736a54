"""Views: perspective crops of panoramas (the transform) and the render stage that shards them."""
from datagen.views.perspective import PanoramaSampler, e2p
from datagen.views.render import render_dataset

__all__ = ["PanoramaSampler", "e2p", "render_dataset"]
