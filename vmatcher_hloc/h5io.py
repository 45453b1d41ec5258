"""hloc's HDF5 layout and crash-safe writes of the features and matches files.

Layout (identical to hloc's ``match_dense``):
  features  ``/<image name>/keypoints`` float32 (N, 2), ``/<image name>/score`` (N,)
  matches   ``/<names_to_pair(n0, n1)>/{keypoints0, keypoints1, scores, matches0, matching_scores0}``

Crash safety (hloc's resume counts a pair as done once its raw matches are written, even without ``matches0``):
the final files are never modified in place. Raw dense matches go to a staging folder ``<matches>.partial/`` as
small chunk files, each written to a temporary name and renamed (atomic). The final files are written as
temporary copies and swapped in by a two-file commit: a ``COMMIT.json`` record is written (atomically) before the
renames and removed after them; a later run that finds the record finishes the renames first. A pair is therefore
either complete in the final file or absent.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Iterable, Mapping

import h5py
import numpy as np

from .errors import HDF5FileError

logger = logging.getLogger(__name__)

MATCH_DATASETS = ("keypoints0", "keypoints1", "scores", "matches0", "matching_scores0")
RAW_DATASETS = ("keypoints0", "keypoints1", "scores")


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's pair key: ``/`` in each name becomes ``-``, names joined by ``separator`` (two HDF5 levels)."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """Legacy (pre hloc PR #159) single-level pair key ``{n0}_{n1}``."""
    return names_to_pair(name0, name1, separator="_")


def pair_keys(name0: str, name1: str) -> tuple[tuple[str, bool], ...]:
    """The four keys hloc's ``find_pair`` tries, in its order, with their ``reversed`` flag."""
    return ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True),
            (names_to_pair_old(name0, name1), False), (names_to_pair_old(name1, name0), True))


def find_pair(hfile: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Return ``(key, reversed)`` of a stored pair, trying new and legacy keys in both orders (hloc order)."""
    for key, reverse in pair_keys(name0, name1):
        if key in hfile:
            return key, reverse
    raise ValueError(f"Could not find pair {(name0, name1)}... "
                     "Maybe you matched with a different list of pairs? ")


def is_complete_pair(hfile: h5py.File, key: str) -> bool:
    """A pair counts as done only when its group holds ``matches0`` (hloc's half-written pairs do not)."""
    obj = hfile.get(key)
    return isinstance(obj, h5py.Group) and isinstance(obj.get("matches0"), h5py.Dataset)


def open_h5(path: Path | str) -> h5py.File:
    """``h5py.File(path, "r")``; a file that cannot be opened is an :class:`HDF5FileError` naming it (h5py's own
    message does not)."""
    if not Path(path).is_file():
        raise HDF5FileError(f"{path}: HDF5 file not found")
    try:
        return h5py.File(str(path), "r", libver="latest")
    except OSError as err:
        raise HDF5FileError(f"{path}: cannot open the HDF5 file ({err}); a run killed while writing it, in hloc or "
                            "elsewhere, can leave it truncated: delete it to start again") from None


def list_h5_names(path: Path) -> list[str]:
    """Parent-group path of every dataset (hloc ``list_h5_names``), sorted for determinism."""
    names = set()
    with open_h5(path) as fd:
        def visit(_, obj):
            if isinstance(obj, h5py.Dataset):
                names.add(obj.parent.name.strip("/"))
        fd.visititems(visit)
    return sorted(names)


def names_with_dataset(path: Path, key: str) -> list[str]:
    """Names of the groups (images) that hold a dataset called ``key``, sorted."""
    names = []
    with open_h5(path) as fd:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and name.rsplit("/", 1)[-1] == key:
                names.append(obj.parent.name.strip("/"))
        fd.visititems(visit)
    return sorted(set(names))


def list_feature_names(path: Path) -> list[str]:
    """Names of the images that have a ``keypoints`` dataset in a features file."""
    return names_with_dataset(path, "keypoints")


def read_named_datasets(paths: list[Path], names: list[str], key: str) -> np.ndarray:
    """Stack dataset ``key`` of each name in ``names`` from the first file of ``paths`` that has it (a later
    file wins, as in hloc); a ``KeyError`` names the images that have none."""
    owner = {}
    for path in paths:
        for name in names_with_dataset(path, key):
            owner[name] = path
    missing = [n for n in names if n not in owner]
    if missing:
        raise KeyError(f"no {key} for {len(missing)} images, e.g. {', '.join(missing[:5])}")
    handles = {p: open_h5(p) for p in set(owner.values())}
    try:
        return np.stack([handles[owner[n]][n][key][()] for n in names])
    finally:
        for h in handles.values():
            h.close()


def get_keypoints(path: Path, name: str,
                  return_uncertainty: bool = False) -> np.ndarray | tuple[np.ndarray, float | None]:
    """The ``keypoints`` array of an image (stored dtype), optionally with its ``uncertainty`` attribute."""
    with open_h5(path) as hfile:
        if not isinstance(hfile.get(f"{name}/keypoints"), h5py.Dataset):
            raise HDF5FileError(f"{path}: no keypoints for image {name!r}")
        dset = hfile[name]["keypoints"]
        p = dset.__array__()
        uncertainty = dset.attrs.get("uncertainty")
    return (p, uncertainty) if return_uncertainty else p


def get_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """``(matches (K, 2) [idx0, idx1], scores (K,))`` of a pair, columns flipped for a reversed key."""
    with open_h5(path) as hfile:
        pair, reverse = find_pair(hfile, name0, name1)
        matches = hfile[pair]["matches0"].__array__()
        scores = hfile[pair]["matching_scores0"].__array__()
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1)
    if reverse:
        matches = np.flip(matches, -1)
    return matches, scores[idx]


def write_features(fd: h5py.File, name: str, keypoints: np.ndarray, score: np.ndarray) -> None:
    """Replace the ``keypoints``/``score`` group of one image (hloc match_dense layout)."""
    if name in fd:
        del fd[name]
    grp = fd.create_group(name)
    grp.create_dataset("keypoints", data=keypoints)
    grp.create_dataset("score", data=score)


def is_pair_group(hfile: h5py.File, key: str) -> bool:
    """Whether ``key`` holds one pair (complete, half-written or empty), not the group of an image's pairs: a
    legacy key ``a.jpg_b.jpg`` can also be the first name of other pairs (``a.jpg_b.jpg/c.jpg``)."""
    obj = hfile.get(key)
    return isinstance(obj, h5py.Group) and not any(isinstance(v, h5py.Group) for v in obj.values())


def write_pair(fd: h5py.File, key: str, data: Mapping[str, np.ndarray]) -> None:
    """Replace a pair group with the five match datasets, in hloc's creation order."""
    if key in fd:
        del fd[key]
    grp = fd.create_group(key)
    for name in MATCH_DATASETS:
        grp.create_dataset(name, data=data[name])


# ---------------------------------------------------------------------------------------------------------------
# atomic file helpers and the two-file commit

def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def tmp_path_for(path: Path) -> Path:
    """Temporary name next to ``path`` (same file system, so ``os.replace`` is atomic)."""
    return path.with_name(path.name + ".tmp-commit")


def check_room_for_copies(paths: Iterable[Path]) -> None:
    """Each commit writes a full copy of the existing files next to them (then renames it in): fail before any
    matching, naming the folder, when the disk cannot hold those copies."""
    need: dict[Path, int] = {}
    for path in map(Path, paths):
        if path.is_file():
            need[path.parent] = need.get(path.parent, 0) + path.stat().st_size
    for folder, size in need.items():
        free = shutil.disk_usage(folder).free
        if free < size:
            raise HDF5FileError(f"{folder}: {free / 2**30:.1f} GiB free, but updating its HDF5 files writes a "
                                f"{size / 2**30:.1f} GiB copy of them first (then renames it in): free some space")


def start_copy(path: Path) -> Path:
    """Copy ``path`` (if it exists) to its temporary name and return that name, ready to be appended to."""
    tmp = tmp_path_for(path)
    if tmp.exists():
        tmp.unlink()
    if path.exists():
        shutil.copyfile(path, tmp)
    return tmp


def commit(staging: Path, renames: Iterable[tuple[Path, Path]]) -> None:
    """Swap finished temporary files in: record the renames, perform them, then drop the record."""
    renames = [(Path(a), Path(b)) for a, b in renames]
    for tmp, _ in renames:
        fsync_file(tmp)
    record = staging / "COMMIT.json"
    atomic_write_text(record, json.dumps([[str(a), str(b)] for a, b in renames]))
    finish_commit(staging)


def finish_commit(staging: Path) -> bool:
    """Complete the renames of an interrupted commit (idempotent); return whether a record was found."""
    record = staging / "COMMIT.json"
    if not record.exists():
        return False
    for tmp, final in json.loads(record.read_text()):
        tmp, final = Path(tmp), Path(final)
        if tmp.exists():
            os.replace(tmp, final)
            _fsync_dir(final.parent)
    record.unlink()
    return True


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class Staging:
    """Crash-safe store of raw dense matches for the pairs of one matches file (``<matches>.partial/``).

    Pairs are buffered in memory and flushed as immutable chunk files (``dense-NNNNNN.h5``, written under a
    temporary name and renamed), so a SIGKILL loses at most the unflushed buffer and never corrupts stored pairs.
    A fingerprint of the dense settings (model, preprocessing, image folder) guards against reusing stale pairs.

    A chunk stores its pairs packed: ``keys``, ``offsets``, ``flipped`` and the three raw datasets concatenated
    (six datasets per chunk instead of three per pair: a Ray driver stages ~10x faster). A buffer whose arrays
    differ in dtype or width is written one group per pair (the earlier layout, still read), so stored dtypes
    never change.
    """

    def __init__(self, match_path: Path, fingerprint: str, flush_pairs: int = 64, flush_seconds: float = 30.0):
        self.dir = Path(str(match_path) + ".partial")
        self.fingerprint = fingerprint
        self.flush_pairs = flush_pairs
        self.flush_seconds = flush_seconds
        self.index: dict[str, Path] = {}  # pair key -> chunk file
        self.flipped: dict[str, bool] = {}
        self._rows: dict[str, tuple[int, int]] = {}  # pair key -> its rows in a packed chunk
        self._buffer: dict[str, tuple] = {}
        self._handles: dict[Path, h5py.File] = {}
        self._next = 0
        self._last_flush = None

    # -- opening ---------------------------------------------------------------------------------------------
    def open(self) -> "Staging":
        """Finish an interrupted commit, drop stale or partial files, and index the stored pairs."""
        if self.dir.exists():
            if finish_commit(self.dir):
                logger.info("Completed the commit of an interrupted run.")
            manifest = self.dir / "manifest.json"
            stored = json.loads(manifest.read_text()).get("fingerprint") if manifest.exists() else None
            if stored != self.fingerprint:
                if stored is not None:
                    logger.warning("Discarding staged dense matches in %s: computed with other settings.", self.dir)
                shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.dir / "manifest.json", json.dumps({"fingerprint": self.fingerprint}))
        for tmp in self.dir.glob("*.tmp"):
            tmp.unlink()
        for chunk in sorted(self.dir.glob("dense-*.h5")):
            try:
                for key, flipped, rows in chunk_pairs(chunk):
                    self.index[key], self.flipped[key] = chunk, flipped
                    if rows is None:
                        self._rows.pop(key, None)
                    else:
                        self._rows[key] = rows
            except OSError:  # cannot happen with atomic renames; be tolerant of foreign files
                logger.warning("Ignoring unreadable staging file %s.", chunk)
                continue
            self._next = max(self._next, int(chunk.stem.split("-")[1]) + 1)
        return self

    def __contains__(self, key: str) -> bool:
        return key in self.index or key in self._buffer

    # -- writing ---------------------------------------------------------------------------------------------
    def add(self, key: str, kpts0: np.ndarray, kpts1: np.ndarray, scores: np.ndarray, flipped: bool) -> None:
        import time
        now = time.monotonic()
        if self._last_flush is None:
            self._last_flush = now
        self._buffer[key] = (kpts0, kpts1, scores, flipped)
        if len(self._buffer) >= self.flush_pairs or now - self._last_flush >= self.flush_seconds:
            self.flush()

    def flush(self) -> None:
        import time
        self._last_flush = time.monotonic()
        if not self._buffer:
            return
        chunk = self.dir / f"dense-{self._next:06d}.h5"
        tmp = chunk.with_name(chunk.name + ".tmp")
        values = list(self._buffer.values())
        packed = all(_signature(v) == _signature(values[0]) for v in values)
        rows = {}
        with h5py.File(tmp, "w") as fd:
            if packed:
                sizes = [len(v[2]) for v in values]
                offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
                fd.create_dataset("keys", data=list(self._buffer), dtype=h5py.string_dtype())
                fd.create_dataset("offsets", data=offsets)
                fd.create_dataset("flipped", data=np.array([bool(v[3]) for v in values]))
                for i, name in enumerate(RAW_DATASETS):
                    fd.create_dataset(name, data=np.concatenate([v[i] for v in values]))
                rows = {key: (int(offsets[j]), int(offsets[j + 1])) for j, key in enumerate(self._buffer)}
            else:
                for key, (k0, k1, sc, flipped) in self._buffer.items():
                    grp = fd.create_group(key)
                    grp.create_dataset("keypoints0", data=k0)
                    grp.create_dataset("keypoints1", data=k1)
                    grp.create_dataset("scores", data=sc)
                    grp.attrs["flipped"] = bool(flipped)
        fsync_file(tmp)
        os.replace(tmp, chunk)
        _fsync_dir(self.dir)
        for key, value in self._buffer.items():
            self.index[key] = chunk
            self.flipped[key] = value[3]
            if key in rows:
                self._rows[key] = rows[key]
            else:
                self._rows.pop(key, None)
        self._next += 1
        self._buffer.clear()

    # -- reading ---------------------------------------------------------------------------------------------
    def read(self, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if key in self._buffer:
            return self._buffer[key][:3]
        chunk = self.index[key]
        fd = self._handles.get(chunk)
        if fd is None:
            fd = self._handles[chunk] = h5py.File(chunk, "r")
        if key in self._rows:
            start, end = self._rows[key]
            return tuple(fd[name][start:end] for name in RAW_DATASETS)
        grp = fd[key]
        return tuple(grp[name][()] for name in RAW_DATASETS)

    def close(self) -> None:
        for fd in self._handles.values():
            fd.close()
        self._handles.clear()

    def remove(self) -> None:
        self.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def _signature(value: tuple) -> tuple:
    """What arrays must share to be concatenated without changing what is read back: dtypes and widths."""
    return tuple((np.asarray(a).dtype.str, np.asarray(a).shape[1:]) for a in value[:3])


def chunk_pairs(chunk: Path) -> list[tuple[str, bool, tuple[int, int] | None]]:
    """``(pair key, flipped, (start, end) rows or None)`` of every pair of a staging chunk (either layout)."""
    with h5py.File(chunk, "r") as fd:
        if "offsets" in fd:
            offsets = fd["offsets"][()]
            return [(key, bool(flipped), (int(offsets[j]), int(offsets[j + 1])))
                    for j, (key, flipped) in enumerate(zip(fd["keys"].asstr()[()], fd["flipped"][()]))]
        return [(key, flipped, None) for key, flipped in _iter_pairs(fd)]


def _iter_pairs(fd: h5py.File):
    """(key, flipped) of every pair group (two levels: ``n0/n1``) of a per-pair staging chunk."""
    for top in fd.values():
        for grp in top.values():
            if isinstance(grp, h5py.Group) and "scores" in grp:
                yield grp.name.strip("/"), bool(grp.attrs.get("flipped", False))


def check_name(name: str) -> str | None:
    """Reason why an image name cannot be stored as an HDF5 path (hloc layout), or None if it is fine."""
    if not name:
        return "empty name"
    if name.startswith("/") or "//" in name or name.endswith("/"):
        return "leading, trailing or doubled '/'"
    if any(part in (".", "..") for part in name.split("/")):
        return "'.' or '..' path component"
    if any(c in name for c in "\t\n\r"):
        return "tab or newline in the name"
    return None
