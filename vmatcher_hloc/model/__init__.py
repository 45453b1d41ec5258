"""The VMatcher network: one module per part of the paper.

backbone (VGG) -> blocks (pre-norm residual stream of mamba (+ scan), mlp and attention mixers)
-> coarse (dual-softmax / Opt matching) -> fine (preprocess + two-stage refinement) -> matcher (top level).
"""

from .matcher import VMatcher, check_image_size

__all__ = ["VMatcher", "check_image_size"]
