"""The reference relative-rotation model (Cai et al. 2021): Siamese ResUNet, 4D correlation volume,
three 360-bin classification heads (relative yaw, pitch 1, pitch 2).

corr.py (the correlation volume), extractor.py (the encoder), model.py (wiring, heads, loss),
checkpoint.py (run files and the model they rebuild), device.py (device and autocast dtype).
"""
from datagen.model.corr import correlation_volume
from datagen.model.extractor import ResUNetEncoder
from datagen.model.model import HEADS, AngleHead, RotationModel, count_parameters, rotation_loss

__all__ = ["HEADS", "AngleHead", "ResUNetEncoder", "RotationModel", "correlation_volume", "count_parameters",
           "rotation_loss"]
