"""Dataset loaders. Importing this package registers every loader in ``slam.datasets.base``."""

from slam.datasets import euroc, folder, kitti, nyu, synthetic, tum, video  # noqa: F401
from slam.datasets.base import Dataset, available_datasets, build_dataset, register_dataset

__all__ = ["Dataset", "available_datasets", "build_dataset", "register_dataset"]
