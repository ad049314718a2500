"""Demonstration files and history-window batches (recording them with a benchmark's scripted
expert is `limode.recording`, above the benchmarks)."""
from limode.data.dataset import WindowDataset
from limode.data.hdf5 import Demos, Episode, read_demos, write_demos

__all__ = ["WindowDataset", "Demos", "Episode", "read_demos", "write_demos"]
