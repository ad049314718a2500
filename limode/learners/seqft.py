"""SeqFT: sequential full fine-tuning of the whole policy, task after task."""
from limode.learners import register
from limode.learners.base import Learner


@register("seqft")
class SeqFT(Learner):
    name = "seqft"
