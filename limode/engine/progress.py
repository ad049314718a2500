"""Progress output of the engine: one line per event, and tqdm bars on a terminal only."""
from __future__ import annotations

from tqdm.auto import tqdm

BARS = {"disable": None}  # progress bars: on a terminal only (tqdm's None); parallel jobs turn them off


def log(msg: str) -> None:
    tqdm.write(msg)
