"""Exceptions for errors caused by the input; each message names the file, pair or key at fault."""


class VMatcherError(ValueError):
    """Base class: an input problem reported to the user in one line (the CLI exits with code 2)."""


class ImageError(VMatcherError):
    """An image is missing, unreadable, too small or not an image."""


class CheckpointError(VMatcherError):
    """A weights file is unreadable or does not fit the model (missing / unexpected / mis-shaped keys)."""


class WeightsDownloadError(VMatcherError):
    """Weights could not be downloaded or failed their size/checksum check."""


class HDF5FileError(VMatcherError):
    """An HDF5 features / matches file cannot be opened or lacks an image (e.g. truncated by a killed run)."""
