"""Frames, sequences, environments and datasets, with the native on-disk format."""

from topocli.data.model import Dataset, Environment, Frame, FrameRecord, Sequence
from topocli.data.native import DATASET_SCHEMA, DatasetWriter, load_dataset

__all__ = [
    "DATASET_SCHEMA",
    "Dataset",
    "DatasetWriter",
    "Environment",
    "Frame",
    "FrameRecord",
    "Sequence",
    "load_dataset",
]
