"""The TAIL-style policy: encoders, FiLM, temporal transformer, GMM head."""
from limode.policy.gmm import GMMHead
from limode.policy.model import Policy

__all__ = ["Policy", "GMMHead"]
