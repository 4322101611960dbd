"""Datasets: the two layouts on disk (:mod:`~nerf.data.layouts`), the images of a split in memory
(:mod:`~nerf.data.dataset`) and training ray batches (:mod:`~nerf.data.batches`)."""

from nerf.data.batches import RayBatch, sample_ray_batch
from nerf.data.dataset import (
    BYTES_PER_PIXEL,
    Dataset,
    ImageSet,
    composite,
    load_dataset,
    load_split,
)
from nerf.errors import DatasetError

__all__ = [
    "BYTES_PER_PIXEL",
    "Dataset",
    "DatasetError",
    "ImageSet",
    "RayBatch",
    "composite",
    "load_dataset",
    "load_split",
    "sample_ray_batch",
]
