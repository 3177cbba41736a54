"""The reference relative-rotation model (Cai et al. 2021): Siamese ResUNet, 4D correlation volume,
three 360-bin classification heads (relative yaw, pitch 1, pitch 2)."""
from .corr import correlation_volume
from .extractor import ResUNetEncoder
from .model import HEADS, NUM_BINS, AngleHead, RotationModel, count_parameters, rotation_loss

__all__ = ["HEADS", "NUM_BINS", "AngleHead", "ResUNetEncoder", "RotationModel", "correlation_volume",
           "count_parameters", "rotation_loss"]
