"""Pre-training of the frozen node-feature encoders on objects from demos.

Paper, supplementary "Pre-Trained Models": the crop encoders and the PointNet are trained
with a reconstruction loss on all objects extracted from the demos at every 10th step.
:class:`ObjectCropDataset` and :class:`ObjectPointDataset` collect those objects,
:class:`ObjectDataModule` serves them to :class:`CropPretrainModule` and
:class:`PointPretrainModule`, which write the frozen encoder with
:func:`~sir_pyg.encoders.save_encoder` when training ends::

    python -m sir_pyg fit -c conf/pretrain/crop_resnet8.yaml
    python -m sir_pyg fit -c conf/pretrain/pointnet.yaml --data.init_args.data_path demos.hdf5
"""

from __future__ import annotations

from sir_pyg.pretrain.crop_autoencoder import CropPretrainModule
from sir_pyg.pretrain.datamodule import ObjectDataModule
from sir_pyg.pretrain.object_crops import ObjectCropDataset
from sir_pyg.pretrain.object_points import ObjectPointDataset
from sir_pyg.pretrain.point_autoencoder import PointPretrainModule

__all__ = [
    "CropPretrainModule",
    "ObjectCropDataset",
    "ObjectDataModule",
    "ObjectPointDataset",
    "PointPretrainModule",
]
