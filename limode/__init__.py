"""limode: Lifelong Mixture of Dynamic Experts (LiMoDE) for lifelong robot manipulation learning."""
__version__ = "0.1.0"
