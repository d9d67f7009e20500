"""Frozen pre-trained node-feature encoders: crop encoders (ResNet8, ResNet18), a PointNet,
their reconstruction autoencoders, the Chamfer distance, and checkpoint save/load."""

from sir_pyg.encoders._registry import ENCODER_REGISTRY, register_encoder
from sir_pyg.encoders.chamfer import chamfer_distance
from sir_pyg.encoders.checkpoint import load_encoder, read_checkpoint, save_encoder
from sir_pyg.encoders.crop_decoder import CropAutoencoder, CropDecoder
from sir_pyg.encoders.pointnet import (
    PointAutoencoder,
    PointNetDecoder,
    PointNetEncoder,
    center_points,
)
from sir_pyg.encoders.resnet8 import ResNet8
from sir_pyg.encoders.resnet18 import ResNet18Encoder

__all__ = [
    "ENCODER_REGISTRY",
    "CropAutoencoder",
    "CropDecoder",
    "PointAutoencoder",
    "PointNetDecoder",
    "PointNetEncoder",
    "ResNet8",
    "ResNet18Encoder",
    "center_points",
    "chamfer_distance",
    "load_encoder",
    "read_checkpoint",
    "register_encoder",
    "save_encoder",
]
