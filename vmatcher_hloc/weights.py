"""Where VMatcher weights come from: shipped with the package, the official Google Drive files, or a path.

* Official B/T checkpoints (spec §1) are downloaded once into :func:`cache_dir` and checked on every later
  use against the size and sha256 recorded next to them (``<file>.json``). The download uses ``gdown`` when
  it is installed, else plain ``urllib`` with Google Drive's "can't scan for viruses" confirm page handled.
  The Drive base URL can be redirected (``VMATCHER_HLOC_GDRIVE_URL`` or ``base_url=``), which the tests use
  to serve a checkpoint from 127.0.0.1.
* Shipped weights live in ``vmatcher_hloc/weights/`` (registry :data:`SHIPPED`).

CLI: ``vmatcher-hloc weights {list, download NAME, info PATH}``.
"""

from __future__ import annotations

import argparse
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

from .checkpoint import count_parameters, inspect_state, read_checkpoint
from .errors import CheckpointError, WeightsDownloadError

logger = logging.getLogger(__name__)

GDRIVE_URL_ENV = "VMATCHER_HLOC_GDRIVE_URL"
DEFAULT_GDRIVE_URL = "https://drive.google.com"
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

#: model name -> file in WEIGHTS_DIR (weights trained by this project, shipped in the wheel)
SHIPPED: dict[str, str] = {"vmatcher-t": "vmatcher-t_homography.pt"}


@dataclass(frozen=True)
class OfficialWeights:
    name: str
    drive_id: str
    filename: str

    @property
    def page(self) -> str:
        return f"https://drive.google.com/file/d/{self.drive_id}/view"


#: the checkpoints released with the paper (spec §1); no Bi checkpoint was released
OFFICIAL: dict[str, OfficialWeights] = {
    "vmatcher-b": OfficialWeights("vmatcher-b", "1ENP_DhAihiv5WJrRWoAXmOHUdrddJaxU", "vmatcher-b_official.ckpt"),
    "vmatcher-t": OfficialWeights("vmatcher-t", "1TRiKdPhGjpQ1F2_O9KJ8CyaPffWfNf61", "vmatcher-t_official.ckpt"),
}
KNOWN_MODELS = ("vmatcher-b", "vmatcher-t", "vmatcher-b-bi", "vmatcher-t-bi")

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


def verify(path: Path, source: str = "unknown") -> Path:
    """Check a cached file against its sidecar (recording one when absent, e.g. for a hand-placed file)."""
    side = sidecar_path(path)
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


def official_path(name: str, cache: Path | None = None) -> Path:
    return (cache or cache_dir()) / _official(name).filename


def _official(name: str) -> OfficialWeights:
    key = name.lower()
    if key not in OFFICIAL:
        raise CheckpointError(f"no official weights for {name!r}: only {', '.join(OFFICIAL)} were released")
    return OFFICIAL[key]


def resolve_official(name: str, base_url: str | None = None, cache: Path | None = None, force: bool = False,
                     progress: bool = True, use_gdown: bool | None = None) -> Path:
    """Path of the official checkpoint of ``name``: the verified cached file, else a fresh download.

    ``base_url`` (default ``$VMATCHER_HLOC_GDRIVE_URL`` or https://drive.google.com) replaces the Drive
    host; ``gdown`` is used when importable and the host is the real one (``use_gdown`` forces either way).
    """
    info = _official(name)
    path = official_path(name, cache)
    if path.exists() and not force:
        return verify(path, source=f"gdrive:{info.drive_id}")
    base = (base_url or os.environ.get(GDRIVE_URL_ENV) or DEFAULT_GDRIVE_URL).rstrip("/")
    if use_gdown is None:
        try:
            import gdown  # noqa: F401
            use_gdown = base == DEFAULT_GDRIVE_URL
        except ImportError:
            use_gdown = False
    url = f"{base}/uc?export=download&id={info.drive_id}"
    manual = (f"download it by hand from {info.page} (or `gdown {info.drive_id}`) and save it as {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".part")
    os.close(fd)
    tmp = Path(tmp_name)
    logger.info("downloading the official %s weights to %s", info.name, path)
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
        raise WeightsDownloadError(f"could not download the official {info.name} weights from {url} "
                                   f"({type(err).__name__}: {reason}); {manual}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    data = record(path, source=f"gdrive:{info.drive_id}", sha256=sha)
    logger.info("saved %s (%d bytes, sha256 %s)", path, data["size"], data["sha256"])
    return path


# ---------------------------------------------------------------------------------------------------
# resolution


def shipped_weights(name: str) -> Path | None:
    """The weights file shipped in the package for ``name``, or None when there is none."""
    filename = SHIPPED.get(name.lower())
    path = WEIGHTS_DIR / filename if filename else None
    return path if path is not None and path.is_file() else None


def resolve_weights(name: str, weights: str | os.PathLike | None) -> Path | None:
    """Turn the ``weights`` argument into a file: None -> shipped weights or None (random init, the caller
    warns), ``"shipped"`` -> shipped weights (error when absent), ``"official"`` -> :func:`resolve_official`,
    anything else -> that path (must exist)."""
    if weights is None:
        return shipped_weights(name)
    if isinstance(weights, str) and weights.lower() == "official":
        return resolve_official(name)
    if isinstance(weights, str) and weights.lower() == "shipped":
        path = shipped_weights(name)
        if path is None:
            have = ", ".join(sorted(n for n in SHIPPED if shipped_weights(n))) or "none"
            raise CheckpointError(f"no shipped weights for {name!r} (shipped: {have}); use weights='official'")
        return path
    path = Path(weights).expanduser()
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file not found (give a path, 'official' or 'shipped')")
    return path


# ---------------------------------------------------------------------------------------------------
# CLI


def _recorded_size(side: Path) -> int | None:
    try:
        return int(json.loads(side.read_text())["size"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _cmd_list(args: argparse.Namespace) -> int:
    print(f"cache: {cache_dir()}")
    print(f"{'model':<15} {'shipped':<9} {'official':<10} cached official file")
    for name in KNOWN_MODELS:
        shipped = shipped_weights(name)
        if name in OFFICIAL:
            path = official_path(name)
            side = sidecar_path(path)
            if not path.exists():
                cached = "not downloaded"
            elif side.exists() and _recorded_size(side) != path.stat().st_size:
                cached = f"{path} (does not match {side.name}; delete both to download again)"
            else:
                cached = str(path)
            official = "yes"
        else:
            cached, official = "-", "none"
        print(f"{name:<15} {'yes' if shipped else 'no':<9} {official:<10} {cached}")
        if shipped:
            print(f"{'':<15} shipped: {shipped}")
    return 0


def _cmd_download(args: argparse.Namespace) -> int:
    path = resolve_official(args.name, base_url=args.url, force=args.force)
    data = json.loads(sidecar_path(path).read_text())
    print(f"{path}  {data['size']} bytes  sha256 {data['sha256']}")
    return 0


def _strict_check(ckpt_state: dict, variant: str) -> str:
    try:
        from .config import get_config
        from .model.matcher import VMatcher
    except ImportError:
        return "model not available"
    from .checkpoint import load_weights

    try:
        load_weights(VMatcher(get_config(variant)), ckpt_state, source="checkpoint")
    except CheckpointError as err:
        return f"FAILED: {err}"
    return "ok"


def _cmd_info(args: argparse.Namespace) -> int:
    ckpt = read_checkpoint(args.path)
    info = inspect_state(ckpt.state)
    report: dict[str, Any] = {
        "file": str(ckpt.path),
        "file_size": ckpt.path.stat().st_size,
        "format": ckpt.kind,
        "top_level_keys": ckpt.top_level,
        "entries": len(ckpt.state),
        "parameters": count_parameters(ckpt.state),
        "dtypes": ckpt.dtypes,
        "variant": info.variant,
        "layout": info.describe(),
    }
    if ckpt.meta:
        report["meta"] = ckpt.meta
    if ckpt.stubbed:
        report["unpickled_as_stubs"] = ckpt.stubbed
    if info.variant and not args.no_check:
        report["strict_load"] = _strict_check(ckpt.state, info.variant)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    for key, value in report.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}={v}" for k, v in value.items())
        elif isinstance(value, list):
            value = ", ".join(map(str, value))
        print(f"{key:<15} {value}")
    return 0


def add_subcommands(subparsers: Any) -> None:
    parser = subparsers.add_parser("weights", help="list, download and inspect VMatcher weights")
    actions = parser.add_subparsers(dest="action", required=True)
    p = actions.add_parser("list", help="known models, shipped/official weights and the cache")
    p.set_defaults(func=_cmd_list)
    p = actions.add_parser("download", help="download an official checkpoint into the cache")
    p.add_argument("name", choices=sorted(OFFICIAL))
    p.add_argument("--force", action="store_true", help="download again even when cached")
    p.add_argument("--url", default=None, help=f"Google Drive base URL (default ${GDRIVE_URL_ENV} or Drive)")
    p.set_defaults(func=_cmd_download)
    p = actions.add_parser("info", help="entries, variant, dtypes and parameter count of a weights file")
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--no-check", action="store_true", help="skip the strict load into the model")
    p.set_defaults(func=_cmd_info)

