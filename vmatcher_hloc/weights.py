"""Where VMatcher weights come from: the official release, the files shipped in the package, or a path.

* Official checkpoints (registry :data:`~vmatcher_hloc.registry.MODELS`) are downloaded once into
  :func:`cache_dir` and checked on every later use against the size and sha256 recorded next to them
  (``<file>.json``). The download uses ``gdown`` when it is installed, else plain ``urllib`` with Google
  Drive's "can't scan for viruses" confirm page handled. The Drive base URL can be redirected
  (``VMATCHER_HLOC_GDRIVE_URL`` or ``base_url=``), which the tests use to serve a checkpoint from 127.0.0.1.
* Shipped weights live in ``vmatcher_hloc/weights/``.
"""

from __future__ import annotations

import datetime
import hashlib
import http.client
import http.cookiejar
import json
import logging
import os
import re
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from html import unescape
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import torch

from .errors import CheckpointError, WeightsDownloadError
from .registry import DEFAULT_WEIGHTS, MODELS, WEIGHT_SOURCES, ModelSpec, OfficialSource, get_model, shipped_variants

logger = logging.getLogger(__name__)

GDRIVE_URL_ENV = "VMATCHER_HLOC_GDRIVE_URL"
DEFAULT_GDRIVE_URL = "https://drive.google.com"
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

_CHUNK = 1 << 20
_TIMEOUT_S = 60
_USER_AGENT = "Mozilla/5.0 (X11; Linux x86_64) vmatcher-hloc"


def cache_dir() -> Path:
    """``<torch hub dir>/checkpoints/vmatcher_hloc``, i.e. ``$TORCH_HOME/hub/...``, else
    ``$XDG_CACHE_HOME/torch/hub/...``, else ``~/.cache/torch/hub/...`` (``torch.hub.set_dir`` also applies)."""
    return Path(torch.hub.get_dir()) / "checkpoints" / "vmatcher_hloc"


def sidecar_path(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fd:
        for chunk in iter(lambda: fd.read(_CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _write_json(path: Path, data: dict[str, Any]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as out:
        json.dump(data, out, indent=2)
    os.replace(tmp, path)


def record(path: Path, source: str, sha256: str | None = None) -> dict[str, Any]:
    """Write the size/sha256 sidecar of a weights file and return it."""
    data = {"file": path.name, "size": path.stat().st_size, "sha256": sha256 or _sha256(path), "source": source,
            "recorded": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    _write_json(sidecar_path(path), data)
    return data


def verify(path: Path, source: str = "unknown", sha256: str | None = None) -> Path:
    """Check a cached file against the published ``sha256`` when there is one, else against its sidecar
    (recording one when absent, e.g. for a hand-placed file)."""
    side = sidecar_path(path)
    if sha256 is not None and _sha256(path) != sha256:
        raise WeightsDownloadError(f"{path}: sha256 differs from the published {sha256}: the file is corrupt or "
                                   f"not the official one; delete it to download it again")
    if not side.exists():
        logger.info("%s: no checksum recorded yet; recording size and sha256 now", path)
        record(path, source)
        return path
    try:
        expected = json.loads(side.read_text())
        size, sha = int(expected["size"]), str(expected["sha256"])
    except (ValueError, KeyError, TypeError) as err:
        raise WeightsDownloadError(f"{side}: unreadable checksum file ({err}); delete it to re-record") from None
    actual_size = path.stat().st_size
    actual_sha = _sha256(path) if actual_size == size else None
    if actual_size != size or actual_sha != sha:
        found = f"size {actual_size}" + (f", sha256 {actual_sha}" if actual_sha else "")
        raise WeightsDownloadError(
            f"{path}: file does not match its recorded checksum ({found}; recorded size {size}, sha256 {sha}): "
            f"it is corrupt or was replaced; delete {path} and {side.name} to download it again")
    return path


# ---------------------------------------------------------------------------------------------------
# Google Drive download


class _PageParser(HTMLParser):
    """Collects forms (action, method, hidden inputs) and links of a Drive warning page."""

    def __init__(self) -> None:
        super().__init__()
        self.forms: list[dict[str, Any]] = []
        self.links: list[str] = []
        self._form: dict[str, Any] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "form":
            self._form = {"id": a.get("id", ""), "action": a.get("action", ""),
                          "method": a.get("method", "get").lower(), "inputs": {}}
            self.forms.append(self._form)
        elif tag == "input" and self._form is not None and a.get("name"):
            if a.get("type", "text").lower() in ("hidden", "text", "submit") and "value" in a:
                self._form["inputs"][a["name"]] = a["value"]
        elif tag == "a" and a.get("href"):
            self.links.append(a["href"])

    def handle_endtag(self, tag: str) -> None:
        if tag == "form":
            self._form = None


def _confirm_url(page_url: str, html: str, cookies: http.cookiejar.CookieJar) -> str | None:
    """The URL that confirms the download on a Drive warning page, or None when the page has none.

    Current Drive: a GET form (``id="download-form"``, action drive.usercontent.google.com/download) with
    hidden ``id``, ``export``, ``confirm``, ``uuid``. Old endpoint: a ``confirm=<token>`` link, or the
    token in a ``download_warning*`` cookie.
    """
    parser = _PageParser()
    parser.feed(html)
    forms = sorted(parser.forms, key=lambda f: f["id"] != "download-form")
    for form in forms:
        if form["method"] == "get" and ("id" in form["inputs"] or form["id"] == "download-form"):
            action = urllib.parse.urljoin(page_url, unescape(form["action"]) or page_url)
            return action.split("?")[0] + "?" + urllib.parse.urlencode(form["inputs"])
    for href in parser.links:
        href = unescape(href)
        if "confirm=" in href:
            return urllib.parse.urljoin(page_url, href)
    token = next((c.value for c in cookies if c.name.startswith("download_warning")), None)
    if token is None:
        m = re.search(r"confirm=([0-9A-Za-z_-]+)", html)
        token = m.group(1) if m else None
    if token is None:
        return None
    parts = urllib.parse.urlsplit(page_url)
    query = dict(urllib.parse.parse_qsl(parts.query))
    query["confirm"] = token
    return urllib.parse.urlunsplit(parts._replace(query=urllib.parse.urlencode(query)))


def _progress(total: int | None, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc=desc,
                disable=None if enabled else True, leave=False)


def _download_urllib(url: str, dst: Path, desc: str, progress: bool) -> str:
    """Fetch ``url`` to ``dst`` through up to three Drive confirm pages; return the sha256 of the bytes."""
    cookies = http.cookiejar.CookieJar()
    opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(cookies))
    for _ in range(4):
        request = urllib.request.Request(url, headers={"User-Agent": _USER_AGENT})
        with opener.open(request, timeout=_TIMEOUT_S) as response:
            ctype = response.headers.get("Content-Type", "")
            if ctype.startswith("text/html"):
                html = response.read(4 << 20).decode("utf-8", "replace")
                next_url = _confirm_url(response.geturl(), html, cookies)
                if next_url is None or next_url == url:
                    title = re.search(r"<title>(.*?)</title>", html, re.S | re.I)
                    raise WeightsDownloadError(
                        f"Google Drive answered {url} with a page without a download link "
                        f"({title.group(1).strip() if title else 'no title'}; quota exceeded or file not shared?)")
                url = next_url
                continue
            total = response.headers.get("Content-Length")
            total = int(total) if total and total.isdigit() else None
            digest, received = hashlib.sha256(), 0
            with open(dst, "wb") as out, _progress(total, desc, progress) as bar:
                for chunk in iter(lambda: response.read(_CHUNK), b""):
                    out.write(chunk)
                    digest.update(chunk)
                    received += len(chunk)
                    bar.update(len(chunk))
            if total is not None and received != total:
                raise WeightsDownloadError(f"download from {url} was cut short: {received} of {total} bytes")
            return digest.hexdigest()
    raise WeightsDownloadError(f"Google Drive kept answering with confirm pages ({url})")


def _download_gdown(drive_id: str, dst: Path, progress: bool) -> None:
    import gdown

    result = gdown.download(id=drive_id, output=str(dst), quiet=not progress)
    if result is None or not dst.exists() or dst.stat().st_size == 0:
        raise WeightsDownloadError(f"gdown could not download Drive file {drive_id}")


def _check_payload(path: Path, source: str) -> None:
    with open(path, "rb") as fd:
        head = fd.read(256).lstrip().lower()
    if not head:
        raise WeightsDownloadError(f"{source} sent an empty file")
    if head.startswith((b"<!doctype html", b"<html")):
        raise WeightsDownloadError(f"{source} sent an HTML page instead of the checkpoint")
    if not (head.startswith(b"pk\x03\x04") or head[:1] == b"\x80"):  # torch zip or legacy pickle
        raise WeightsDownloadError(f"{source} sent a file that is not a PyTorch checkpoint")


def official_path(variant: str, cache: Path | None = None) -> Path:
    """Where the official checkpoint of ``variant`` is (or will be) cached."""
    return (cache or cache_dir()) / _official(variant).filename


def _official(variant: str) -> OfficialSource:
    spec = get_model(variant)
    if spec.official is None:
        have = ", ".join(s.variant for s in MODELS.values() if s.official is not None)
        raise CheckpointError(f"no official weights for VMatcher-{spec.variant}: only {have} were released")
    return spec.official


def resolve_official(variant: str, base_url: str | None = None, cache: Path | None = None, force: bool = False,
                     progress: bool = True, use_gdown: bool | None = None) -> Path:
    """Path of the official checkpoint of ``variant``: the verified cached file, else a fresh download.

    ``base_url`` (default ``$VMATCHER_HLOC_GDRIVE_URL`` or https://drive.google.com) replaces the Drive
    host; ``gdown`` is used when importable and the host is the real one (``use_gdown`` forces either way).
    """
    spec, info = get_model(variant), _official(variant)
    path = official_path(variant, cache)
    if path.exists() and not force:
        return verify(path, source=f"gdrive:{info.drive_id}", sha256=info.sha256)
    base = (base_url or os.environ.get(GDRIVE_URL_ENV) or DEFAULT_GDRIVE_URL).rstrip("/")
    if use_gdown is None:
        try:
            import gdown  # noqa: F401
            use_gdown = base == DEFAULT_GDRIVE_URL
        except ImportError:
            use_gdown = False
    url = f"{base}/uc?export=download&id={info.drive_id}"
    manual = (f"download it by hand from {info.page} (or `gdown {info.drive_id}`) and save it as {path}; "
              f"offline, weights='shipped' uses the weights inside the package "
              f"(variants {', '.join(shipped_variants())})")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".part")
    os.close(fd)
    tmp = Path(tmp_name)
    logger.info("downloading the official VMatcher-%s weights to %s", spec.variant, path)
    try:
        if use_gdown:
            _download_gdown(info.drive_id, tmp, progress)
            sha = None
        else:
            sha = _download_urllib(url, tmp, info.filename, progress)
        _check_payload(tmp, url)
        os.replace(tmp, path)
    except WeightsDownloadError as err:
        raise WeightsDownloadError(f"{err}; {manual}") from None
    except (OSError, http.client.HTTPException, ValueError) as err:  # HTTPError, timeouts, refused, cut
        reason = err if isinstance(err, urllib.error.HTTPError) else getattr(err, "reason", None) or err
        raise WeightsDownloadError(f"could not download the official VMatcher-{spec.variant} weights from {url} "
                                   f"({type(err).__name__}: {reason}); {manual}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    if info.sha256 is not None and (sha or _sha256(path)) != info.sha256:
        path.unlink()
        raise WeightsDownloadError(f"the download from {url} does not have the published sha256 {info.sha256}; "
                                   f"{manual}")
    data = record(path, source=f"gdrive:{info.drive_id}", sha256=sha)
    logger.info("saved %s (%d bytes, sha256 %s)", path, data["size"], data["sha256"])
    return path


# ---------------------------------------------------------------------------------------------------
# resolution


def shipped_weights(variant: str) -> Path | None:
    """The weights file shipped in the package for ``variant``, or None when there is none."""
    spec = get_model(variant)
    path = WEIGHTS_DIR / spec.shipped.filename if spec.shipped is not None else None
    return path if path is not None and path.is_file() else None


def resolve_weights(variant: str, weights: str | os.PathLike = DEFAULT_WEIGHTS) -> Path | None:
    """The file behind a ``weights`` choice for ``variant``; None for ``"random"``.

    ``"official"`` -> the cached official checkpoint, downloaded on first use; ``"shipped"`` -> the file in
    the package (an error naming the variants that have one when this one has none); ``"random"`` -> None;
    anything else -> that path (it must exist).
    """
    if weights is None:
        raise ValueError(f"weights must be one of {', '.join(WEIGHT_SOURCES)} or a path, not None")
    choice = str(weights).lower() if isinstance(weights, str) else None
    if choice == "official":
        return resolve_official(variant)
    if choice == "random":
        return None
    if choice == "shipped":
        path = shipped_weights(variant)
        if path is None:
            have = ", ".join(v for v in shipped_variants() if shipped_weights(v)) or "none"
            raise CheckpointError(f"no shipped weights for VMatcher-{get_model(variant).variant} "
                                  f"(shipped: {have}); use weights='official' or a checkpoint path")
        return path
    path = Path(weights).expanduser()
    if not path.is_file():
        try:  # weights="B", as in hloc's LoFTR-style confs: the variant goes in its own key here
            named = get_model(str(weights)).variant
            hint = f"; {named!r} is a variant: pass variant={named!r}"
        except ValueError:
            hint = ""
        raise CheckpointError(f"{path}: weights file not found (give a path, or one of "
                              f"{', '.join(WEIGHT_SOURCES)}){hint}")
    return path


def describe_cache(spec: ModelSpec) -> str:
    """One line on the cached official file of ``spec``: its path, 'not downloaded', or a mismatch."""
    if spec.official is None:
        return "-"
    path = official_path(spec.variant)
    side = sidecar_path(path)
    if not path.exists():
        return f"not downloaded (goes to {path})"
    if side.exists() and _recorded_size(side) != path.stat().st_size:
        return f"{path} (does not match {side.name}; delete both to download again)"
    return str(path)


def _recorded_size(side: Path) -> int | None:
    try:
        return int(json.loads(side.read_text())["size"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def inspect_file(path: str | os.PathLike, check: bool = True) -> dict[str, Any]:
    """What a weights file holds: format, entries, parameters, dtypes, variant, layout, meta and (``check``)
    whether it loads strictly into its variant."""
    from .checkpoint import count_parameters, inspect_state, load_weights, read_checkpoint

    ckpt = read_checkpoint(path)
    info = inspect_state(ckpt.state)
    report: dict[str, Any] = {
        "file": str(ckpt.path), "file_size": ckpt.path.stat().st_size, "format": ckpt.kind,
        "top_level_keys": ckpt.top_level, "entries": len(ckpt.state), "parameters": count_parameters(ckpt.state),
        "dtypes": ckpt.dtypes, "variant": info.variant, "layout": info.describe(),
    }
    if ckpt.meta:
        report["meta"] = ckpt.meta
    if ckpt.stubbed:
        report["unpickled_as_stubs"] = ckpt.stubbed
    if info.variant and check:
        from .config import get_config
        from .model.matcher import VMatcher

        try:
            load_weights(VMatcher(get_config(info.variant)), ckpt.state, source="checkpoint")
            report["strict_load"] = "ok"
        except CheckpointError as err:
            report["strict_load"] = f"FAILED: {err}"
    return report
