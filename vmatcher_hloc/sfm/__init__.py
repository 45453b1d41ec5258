"""COLMAP mapping for hloc-layout features and matches (hloc's ``reconstruction`` and ``triangulation`` modules).

>>> from vmatcher_hloc.sfm import reconstruction, triangulation
>>> model = reconstruction.main(sfm_dir, images, pairs, features, matches, mapper="incremental")
>>> model = triangulation.main(sfm_dir, reference_model, images, pairs, features, matches)

``database`` holds the COLMAP database helpers, ``summary.summarize`` a JSON-ready description of a model,
``repair.repair_diverged_cameras`` the re-registration of images whose camera diverged, and
``alignment.align_and_compare`` pose errors against ground truth after a similarity alignment.
"""

from . import alignment, database, reconstruction, repair, summary, triangulation
from .alignment import AlignmentError, align_and_compare
from .database import (InvalidMatchesError, MissingFeaturesError, MissingPairError, OptionsError, ReferenceModelError,
                       SfMInputError, UnknownImageError)
from .summary import summarize

__all__ = ["alignment", "database", "reconstruction", "repair", "summary", "triangulation", "align_and_compare",
           "summarize", "AlignmentError", "SfMInputError", "UnknownImageError", "MissingFeaturesError",
           "MissingPairError", "InvalidMatchesError", "OptionsError", "ReferenceModelError"]
