"""vmatcher-hloc: the VMatcher semi-dense matcher for hloc / COLMAP pipelines.

>>> import vmatcher_hloc
>>> matcher = vmatcher_hloc.load_model("vmatcher-t")          # shipped weights
>>> pred = matcher.match("a.jpg", "b.jpg", resize_max=1024)   # keypoints0/1 (N, 2), scores (N,)
"""

__version__ = "0.1.0"

import os as _os
import sys as _sys

if "torch" not in _sys.modules:  # only effective before torch's OpenMP runtime starts; the user's value wins
    # torch and numba (the scan kernel) each bring an OpenMP runtime; spinning idle workers starve each
    # other on small CPUs (measured 2-4x slower forwards on 2 cores)
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .api import Matcher, load_model, load_model_from_checkpoint  # noqa: E402
from .config import VMatcherConfig, get_config  # noqa: E402

__all__ = ["Matcher", "load_model", "load_model_from_checkpoint", "VMatcherConfig", "get_config", "__version__"]
