import os

import pytest
import torch

torch.set_num_threads(2)


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    """Demos and embeddings of the test session go to a fresh cache, never the user's."""
    os.environ["LIMODE_CACHE"] = str(tmp_path_factory.mktemp("limode_cache"))
    os.environ.setdefault("MUJOCO_GL", "egl")
    yield
