"""The model registry: every VMatcher variant, its config preset, its shipped file and its official source.

``load_model``, the hloc confs, the command line and ``vmatcher-hloc weights list`` all read this one table.
A model is named by its variant (``"B"``, ``"T"``, ``"B-Bi"``, ``"T-Bi"``) or by its long name
(``"vmatcher-b"``, ...); where its weights come from is a separate choice (:data:`WEIGHT_SOURCES`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

#: where weights come from: the official release (downloaded once, cached), the files shipped inside the
#: package, or random initialisation (only when asked for by name, e.g. to time the network). A path to a
#: checkpoint is the fourth choice.
WEIGHT_SOURCES = ("official", "shipped", "random")
DEFAULT_WEIGHTS = "official"
DEFAULT_VARIANT = "B"


@dataclass(frozen=True)
class OfficialSource:
    """A checkpoint released with the paper (Google Drive). The authors publish no checksum: size and sha256
    are recorded at the first download and checked on every later use (``sha256`` pins it when known)."""

    drive_id: str
    filename: str
    sha256: str | None = None
    license: str = "Apache-2.0 (upstream repository)"

    @property
    def page(self) -> str:
        return f"https://drive.google.com/file/d/{self.drive_id}/view"


@dataclass(frozen=True)
class ShippedWeights:
    """A weights file inside the package (``vmatcher_hloc/weights/``), trained by this project."""

    filename: str
    data: str
    license: str = "Apache-2.0"


@dataclass(frozen=True)
class ModelSpec:
    name: str
    variant: str
    preset: dict[str, Any] = field(default_factory=dict)  # VMatcherConfig fields that differ from the defaults
    official: OfficialSource | None = None
    shipped: ShippedWeights | None = None


MODELS: dict[str, ModelSpec] = {spec.variant: spec for spec in (
    ModelSpec("vmatcher-b", "B", dict(num_layers=24),
              official=OfficialSource("1ENP_DhAihiv5WJrRWoAXmOHUdrddJaxU", "vmatcher-b_official.ckpt")),
    ModelSpec("vmatcher-t", "T", dict(num_layers=14),
              official=OfficialSource("1TRiKdPhGjpQ1F2_O9KJ8CyaPffWfNf61", "vmatcher-t_official.ckpt"),
              shipped=ShippedWeights("vmatcher-t_homography.pt",
                                     "homographies of single photos + SIFT-SfM pseudo ground truth (docs/MODEL_CARD.md)")),
    ModelSpec("vmatcher-b-bi", "B-Bi", dict(num_layers=24, bidirectional=True)),
    ModelSpec("vmatcher-t-bi", "T-Bi", dict(num_layers=14, bidirectional=True)),
)}

_BY_KEY = {key: spec for spec in MODELS.values() for key in (spec.variant.lower(), spec.name, spec.name.lower(),
                                                              spec.variant.lower().replace("-", ""))}


def get_model(variant: str) -> ModelSpec:
    """The registry entry of a variant (``"T"``) or long name (``"vmatcher-t"``), case-insensitive."""
    spec = _BY_KEY.get(str(variant).strip().lower())
    if spec is None:
        raise ValueError(f"unknown VMatcher variant {variant!r}; choose one of {', '.join(MODELS)} "
                         f"(or {', '.join(s.name for s in MODELS.values())})")
    return spec


def variant_of(num_layers: int, bidirectional: bool) -> ModelSpec | None:
    """The entry whose preset has this depth and scan direction (used to recognise checkpoints)."""
    for spec in MODELS.values():
        if spec.preset.get("num_layers") == num_layers and spec.preset.get("bidirectional", False) == bidirectional:
            return spec
    return None


def shipped_variants() -> list[str]:
    return [spec.variant for spec in MODELS.values() if spec.shipped is not None]


def official_variants() -> list[str]:
    return [spec.variant for spec in MODELS.values() if spec.official is not None]
