"""Demonstration files, scripted-expert collection and history-window batches."""
from limode.data.dataset import WindowDataset
from limode.data.demos import demo_path, ensure_demos, load_task_demos
from limode.data.hdf5 import Demos, Episode, read_demos, write_demos

__all__ = ["WindowDataset", "Demos", "Episode", "read_demos", "write_demos", "demo_path", "ensure_demos",
           "load_task_demos"]
