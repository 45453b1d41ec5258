"""vmatcher-hloc: the VMatcher semi-dense matcher for hloc / COLMAP pipelines.

>>> import vmatcher_hloc
>>> matcher = vmatcher_hloc.load_model("T", weights="shipped")  # or weights="official" (the default)
>>> pred = matcher.match("a.jpg", "b.jpg", resize_max=1024)     # keypoints0/1 (N, 2), scores (N,) in [0, 1]

Importing the package sets two process settings unless they are already set (``VMATCHER_TUNE_PROCESS=0``
skips both): ``OMP_WAIT_POLICY=PASSIVE`` and glibc's malloc thresholds (see :mod:`vmatcher_hloc.runtime`).
"""

__version__ = "0.1.0"

from . import runtime as _runtime

_runtime.set_omp_passive_wait()  # before torch starts OpenMP
_runtime.tune_malloc()

from .api import Matcher, load_model, load_model_from_checkpoint  # noqa: E402
from .config import VMatcherConfig, get_config  # noqa: E402

__all__ = ["Matcher", "load_model", "load_model_from_checkpoint", "VMatcherConfig", "get_config", "__version__"]
