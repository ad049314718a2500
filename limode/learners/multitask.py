"""Multi-task upper bound: at task k, full training on the union of tasks 0..k."""
from limode.data.dataset import WindowDataset
from limode.learners import register
from limode.learners.base import Learner


@register("multitask")
class MultiTask(Learner):
    name = "multitask"
    told = "all data"

    def training_data(self, k, demos, lang, history, keys):
        return WindowDataset(demos[:k + 1], lang[:k + 1], history, keys)
