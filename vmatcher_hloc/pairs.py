"""Image-pair generators writing hloc's pairs text format, and its parser.

Format: one pair per line, ``name0 name1`` separated by one space, lines joined by ``\\n`` with no trailing newline.
hloc splits lines on whitespace, so it cannot read names that contain spaces. Project decision: such a pair is
written as ``name0<TAB>name1`` (names may then contain spaces, never tabs or newlines); :func:`parse_retrieval`
splits a line on its tab when it has one, otherwise on whitespace (exactly two tokens, like hloc). Writers warn
when they emit tab lines, since hloc's own parser rejects them.

Generators: exhaustive (all i < j, or query x reference), sequential (window, optional loop closure: circular
wrap-around and/or retrieval outside the window), retrieval (global descriptors, or top-k of a retrieval file),
covisibility in a COLMAP model (top-k images by shared 3D points, as hloc's ``pairs_from_covisibility``).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np

from .errors import ImageError, VMatcherError
from .h5io import list_h5_names, names_with_dataset, read_named_datasets
from .images import list_images as _list_image_files

if TYPE_CHECKING:
    import pycolmap
    import scipy.sparse

logger = logging.getLogger(__name__)

Pair = tuple[str, str]
#: an image list: a list file (str or Path) or the names themselves
Names = str | Path | Iterable[str]
#: a name prefix or several
Prefix = str | Sequence[str]


class PairsError(VMatcherError):
    """A pairs file or an image list is malformed."""


# ---------------------------------------------------------------------------------------------------------------
# reading and writing

def parse_pairs(path: str | Path) -> list[Pair]:
    """Pairs of a pairs file in file order (empty lines skipped; tab-separated lines may hold names with spaces)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pairs file not found: {path}")
    pairs = []
    for lineno, line in enumerate(path.read_text().rstrip("\n").split("\n"), 1):
        line = line.rstrip("\r")
        if not line.strip():
            continue
        parts = line.split("\t") if "\t" in line else line.split()
        if len(parts) != 2 or not all(parts):
            raise PairsError(f"{path}:{lineno}: expected two image names, got {line!r} "
                             "(names with spaces need a tab between the two names)")
        pairs.append((parts[0], parts[1]))
    return pairs


def unique_pairs(pairs: Sequence[Pair], skip_self: bool = False) -> list[Pair]:
    """Drop repeated pairs and reversed duplicates, keeping the first orientation, in file order;
    ``skip_self`` also drops (with a warning) pairs of an image with itself."""
    seen, out = set(), []
    for a, b in pairs:
        if skip_self and a == b:
            logger.warning("Skipping the self-pair (%s, %s).", a, b)
            continue
        if (a, b) in seen or (b, a) in seen:
            continue
        seen.add((a, b))
        out.append((a, b))
    return out


def parse_retrieval(path: str | Path) -> dict[str, list[str]]:
    """hloc ``parse_retrieval``: ``{name0: [name1, ...]}`` in file order."""
    retrieval: dict[str, list[str]] = defaultdict(list)
    for q, r in parse_pairs(path):
        retrieval[q].append(r)
    return dict(retrieval)


def format_pair(name0: str, name1: str) -> str:
    for name in (name0, name1):
        if not name or any(c in name for c in "\t\n\r"):
            raise PairsError(f"image name {name!r} cannot be written to a pairs file (empty, tab or newline)")
    if " " in name0 or " " in name1 or name0 != name0.strip() or name1 != name1.strip():
        return f"{name0}\t{name1}"
    return f"{name0} {name1}"


def write_pairs(pairs: Iterable[Pair], output: str | Path) -> list[Pair]:
    """Write pairs in hloc's format (no trailing newline) and log their number; returns the pairs."""
    pairs = list(pairs)
    lines = [format_pair(a, b) for a, b in pairs]
    n_tab = sum("\t" in line for line in lines)
    if n_tab:
        logger.warning("%d pairs involve image names with spaces: written tab-separated, which hloc's own "
                       "parse_retrieval cannot read (vmatcher_hloc can).", n_tab)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text("\n".join(lines))
    logger.info("Found %d pairs.", len(pairs))
    return pairs


def list_images(image_dir: str | Path) -> list[str]:
    """Image files under ``image_dir`` (recursive), as sorted ``/``-separated names relative to it."""
    try:
        names, _ = _list_image_files(image_dir)
    except ImageError as err:
        raise FileNotFoundError(str(err)) from None
    if not names:
        raise PairsError(f"no images found in {image_dir}")
    return names


def parse_image_list(path: str | Path) -> list[str]:
    """Names of an hloc image list (``name [camera ...]`` per line, ``#`` comments; a tab ends a name with spaces)."""
    names = []
    for line in Path(path).read_text().split("\n"):
        line = line.rstrip("\r")
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        names.append(line.split("\t")[0] if "\t" in line else line.split()[0])
    if not names:
        raise PairsError(f"image list {path} is empty")
    return names


def _names(image_list: Names | None = None, image_dir: Path | None = None, features: Path | None = None,
           what: str = "image list") -> list[str] | None:
    if image_list is not None:
        if isinstance(image_list, (str, Path)):
            return parse_image_list(image_list)
        return list(image_list)
    if image_dir is not None:
        return list_images(image_dir)
    if features is not None:
        return list_h5_names(features)
    return None


# ---------------------------------------------------------------------------------------------------------------
# generators

def pairs_from_exhaustive(output: Path, image_list: Names | None = None, features: Path | None = None,
                          ref_list: Names | None = None, ref_features: Path | None = None,
                          image_dir: Path | None = None, ref_dir: Path | None = None) -> list[Pair]:
    """All pairs i < j of one image set, or the full product query x reference (hloc ``pairs_from_exhaustive``)."""
    names_q = _names(image_list, image_dir, features)
    if names_q is None:
        raise ValueError("Provide either a list of images, an image folder or a feature file.")
    names_ref = _names(ref_list, ref_dir, ref_features)
    if names_ref is None:
        pairs = [(a, b) for i, a in enumerate(names_q) for b in names_q[i + 1:]]
    else:
        pairs = [(a, b) for a in names_q for b in names_ref]
    return write_pairs(pairs, output)


def pairs_from_sequential(output: Path, image_list: Names | None = None, image_dir: Path | None = None,
                          window: int = 5, loop_closure: bool = False, retrieval: Path | None = None,
                          descriptors: Path | None = None, num_loc: int = 5) -> list[Pair]:
    """Each image with its next ``window`` images (video / sequence order = list order, or sorted names).

    ``loop_closure``: the sequence is a loop, so the window wraps from the last images to the first ones.
    ``descriptors`` (hloc global-descriptor file) or ``retrieval`` (a pairs file, rank order): additionally the
    top ``num_loc`` retrieved images outside the window (loop-closure candidates).
    """
    names = _names(image_list, image_dir)
    if names is None:
        raise ValueError("Provide an image list or an image folder.")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    n = len(names)
    seen, pairs = set(), []

    def add(a: int, b: int) -> None:
        if a != b and (a, b) not in seen and (b, a) not in seen:
            seen.add((a, b))
            pairs.append((names[a], names[b]))

    for i in range(n):
        for k in range(1, window + 1):
            j = i + k
            if j >= n:
                if not loop_closure:
                    break
                j %= n
            add(i, j)
    if descriptors is not None or retrieval is not None:
        index = {name: i for i, name in enumerate(names)}
        if descriptors is not None:
            i = np.arange(n)
            dist = np.abs(i[:, None] - i[None])
            if loop_closure:
                dist = np.minimum(dist, n - dist)
            ranked = _retrieve(descriptors, names, names, num_matched=num_loc, exclude=dist <= window)
        else:
            ranked = parse_retrieval(retrieval)
        for q in names:
            kept = [d for d in ranked.get(q, []) if d in index
                    and not _in_window(index[q], index[d], n, window, loop_closure)][:num_loc]
            for d in kept:
                add(index[q], index[d])
    return write_pairs(pairs, output)


def _in_window(i: int, j: int, n: int, window: int, loop: bool) -> bool:
    d = abs(i - j)
    if loop:
        d = min(d, n - d)
    return d <= window


def _read_descriptors(paths: Sequence[Path], names: Sequence[str], key: str = "global_descriptor") -> np.ndarray:
    try:
        return read_named_datasets(list(paths), list(names), key).astype(np.float32)
    except KeyError as err:
        raise PairsError(str(err.args[0])) from None


def _retrieve(descriptors, query_names, db_names, num_matched, db_descriptors=None,
              exclude: np.ndarray | None = None, min_score: float = 0.0) -> dict[str, list[str]]:
    """Top-``num_matched`` database images per query by descriptor dot product.

    Masked: self-pairs, scores below ``min_score`` (hloc uses 0) and ``exclude`` (a query x database bool array).
    """
    q = _read_descriptors([Path(descriptors)], query_names)
    dbs = [Path(p) for p in (db_descriptors if isinstance(db_descriptors, (list, tuple))
                             else [db_descriptors or descriptors])]
    d = _read_descriptors(dbs, db_names)
    sim = q @ d.T
    invalid = np.array(query_names)[:, None] == np.array(db_names)[None]
    if exclude is not None:
        invalid |= exclude
    invalid |= sim < min_score
    sim = np.where(invalid, -np.inf, sim)
    k = min(num_matched, len(db_names))
    order = np.argsort(-sim, axis=1, kind="stable")[:, :k]  # ties: database order
    out = {}
    for i, name in enumerate(query_names):
        out[name] = [db_names[j] for j in order[i] if np.isfinite(sim[i, j])]
    return out


def _select(names_all: list[str], prefix: Prefix | None = None, names: Names | None = None) -> list[str]:
    if prefix is not None:
        prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        selected = [n for n in names_all if n.startswith(prefix)]
        if not selected:
            raise PairsError(f"Could not find any image with the prefix `{prefix}`.")
        return selected
    if names is not None:
        return parse_image_list(names) if isinstance(names, (str, Path)) else list(names)
    return names_all


def pairs_from_retrieval(descriptors: Path, output: Path, num_matched: int, query_prefix: Prefix | None = None,
                         query_list: Names | None = None, db_prefix: Prefix | None = None,
                         db_list: Names | None = None, db_model: Path | None = None,
                         db_descriptors: Path | list[Path] | tuple[Path, ...] | None = None) -> list[Pair]:
    """hloc ``pairs_from_retrieval``: top-k database images per query by global-descriptor similarity.

    Differences: query order is sorted (hloc's is set order); fewer database images than ``num_matched`` is
    allowed (hloc's ``topk`` fails); ties follow database order.
    """
    db_files = db_descriptors if db_descriptors is not None else descriptors
    db_files = [Path(p) for p in (db_files if isinstance(db_files, (list, tuple)) else [db_files])]
    if db_model is not None:
        import pycolmap
        rec = pycolmap.Reconstruction(str(db_model))
        db_names = [img.name for _, img in sorted(rec.images.items())]
    else:
        db_all = sorted({n for p in db_files for n in names_with_dataset(p, "global_descriptor")})
        db_names = _select(db_all, db_prefix, db_list)
    if not db_names:
        raise PairsError("Could not find any database image.")
    query_names = _select(names_with_dataset(Path(descriptors), "global_descriptor"), query_prefix, query_list)
    ranked = _retrieve(descriptors, query_names, db_names, num_matched, db_files)
    return write_pairs([(q, r) for q in query_names for r in ranked[q]], output)


def pairs_from_retrieval_file(retrieval: Path, output: Path, num_matched: int,
                              query_prefix: Prefix | None = None) -> list[Pair]:
    """Keep the first ``num_matched`` pairs of each query of a ranked retrieval pairs file (e.g. hloc's NetVLAD-50)."""
    ranked = parse_retrieval(retrieval)
    if query_prefix is not None:
        prefix = (query_prefix,) if isinstance(query_prefix, str) else tuple(query_prefix)
        ranked = {q: r for q, r in ranked.items() if q.startswith(prefix)}
    return write_pairs([(q, r) for q, rs in ranked.items() for r in rs[:num_matched]], output)


def covisibility_counts(model: pycolmap.Reconstruction) -> tuple[list[int], dict[int, str], scipy.sparse.csr_matrix]:
    """Image ids (sorted), names and the matrix of shared 3D-point observations of a pycolmap Reconstruction.

    Entry (i, j) = sum over 3D points of (#observations in image i) x (#observations in image j), i.e. hloc's
    count (it loops over every 2D observation of image i and every track element of its point).
    """
    import scipy.sparse as sp

    ids = sorted(model.images.keys())
    row = {image_id: r for r, image_id in enumerate(ids)}
    rows, cols = [], []
    for point_id, point in model.points3D.items():
        for el in point.track.elements:
            if el.image_id in row:
                rows.append(row[el.image_id])
                cols.append(point_id)
    if rows:
        cols = np.unique(np.array(cols), return_inverse=True)[1]
        inc = sp.csr_matrix((np.ones(len(rows), np.int64), (np.array(rows), cols)),
                            shape=(len(ids), int(cols.max()) + 1))
    else:
        inc = sp.csr_matrix((len(ids), 1), dtype=np.int64)
    covis = (inc @ inc.T).tocsr()
    covis.setdiag(0)
    covis.eliminate_zeros()
    return ids, {i: model.images[i].name for i in ids}, covis


def pairs_from_covisibility(model: Path | pycolmap.Reconstruction, output: Path,
                            num_matched: int) -> list[Pair]:
    """hloc ``pairs_from_covisibility``: per image (by id), its ``num_matched`` most covisible images.

    Order: descending number of shared observations, ties by image id (hloc's tie order depends on numpy).
    Images without covisible images are logged and skipped.
    """
    import pycolmap

    if not isinstance(model, pycolmap.Reconstruction):
        if not Path(model).exists():
            raise FileNotFoundError(f"COLMAP model not found: {model}")
        logger.info("Reading the COLMAP model...")
        model = pycolmap.Reconstruction(str(model))
    ids, names, covis = covisibility_counts(model)
    logger.info("Extracting image pairs from covisibility info...")
    pairs = []
    for r, image_id in enumerate(ids):
        start, end = covis.indptr[r], covis.indptr[r + 1]
        other, count = covis.indices[start:end], covis.data[start:end]
        if len(other) == 0:
            logger.info("Image %d does not have any covisibility.", image_id)
            continue
        order = np.lexsort((other, -count))[:num_matched]
        pairs.extend((names[image_id], names[ids[j]]) for j in other[order])
    return write_pairs(pairs, output)
