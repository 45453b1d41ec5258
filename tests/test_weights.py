"""Weights resolution: cache dir, official download through a fake Google Drive on 127.0.0.1, checksums, CLI."""

from __future__ import annotations

import hashlib
import http.server
import json
import socket
import sys
import threading
import types
import urllib.parse
from pathlib import Path

import pytest
import torch

from vmatcher_hloc import cli, weights
from vmatcher_hloc.checkpoint import save_state_dict

from tests.helpers import official_layout
from vmatcher_hloc.errors import CheckpointError, WeightsDownloadError
from vmatcher_hloc.registry import MODELS

T_ID = MODELS["T"].official.drive_id

WARNING_PAGE = """<!DOCTYPE html><html><head><title>Google Drive - Virus scan warning</title></head><body>
<p>Google Drive can't scan this file for viruses.</p>
<form id="download-form" action="{action}" method="get">
<input type="submit" id="uc-download-link" class="goog-inline-block jfk-button" value="Download anyway"/>
<input type="hidden" name="id" value="{id}"><input type="hidden" name="export" value="download">
<input type="hidden" name="confirm" value="t"><input type="hidden" name="uuid" value="0f3c-uuid-42">
</form></body></html>"""


class FakeDrive(http.server.BaseHTTPRequestHandler):
    """Serves ``payload`` like Google Drive; ``mode`` picks the flow (set on the server object)."""

    def log_message(self, *args):  # keep test output clean
        pass

    def _send(self, code: int, body: bytes, ctype: str, length: int | None = None, headers=()):
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body) if length is None else length))
        for key, value in headers:
            self.send_header(key, value)
        self.end_headers()
        self.wfile.write(body)

    def _file(self):
        self._send(200, self.server.payload, "application/octet-stream",
                   headers=[("Content-Disposition", 'attachment; filename="vmatcher_t.ckpt"')])

    def do_GET(self):
        srv = self.server
        parts = urllib.parse.urlsplit(self.path)
        query = dict(urllib.parse.parse_qsl(parts.query))
        srv.log.append((parts.path, query))
        html = "text/html; charset=utf-8"
        if query.get("id") != T_ID:
            return self._send(404, b"<html>not found</html>", html)
        mode = srv.mode
        if mode == "direct":
            return self._file()
        if mode == "form":
            if parts.path == "/uc":
                page = WARNING_PAGE.format(action=f"http://127.0.0.1:{srv.server_port}/download", id=T_ID)
                return self._send(200, page.encode(), html)
            if parts.path == "/download" and query.get("confirm") == "t" and query.get("uuid") == "0f3c-uuid-42":
                return self._file()
            return self._send(403, b"<html>bad confirm</html>", html)
        if mode == "cookie":  # the old endpoint: token in a cookie, echoed back as confirm=
            if query.get("confirm") == "TOK3n" and "download_warning_13=TOK3n" in self.headers.get("Cookie", ""):
                return self._file()
            return self._send(200, b"<html><body>Virus scan warning</body></html>", html,
                              headers=[("Set-Cookie", "download_warning_13=TOK3n; Path=/")])
        if mode == "quota":
            return self._send(200, b"<html><title>Google Drive - Quota exceeded</title>Too many users</html>", html)
        if mode == "truncated":
            return self._send(200, srv.payload[:100], "application/octet-stream", length=len(srv.payload))
        if mode == "html_file":
            return self._send(200, b"<!DOCTYPE html><html>sign in</html>", "application/octet-stream")
        if mode == "error500":
            return self._send(500, b"<html>oops</html>", html)
        raise AssertionError(mode)


@pytest.fixture
def payload(tmp_path) -> bytes:
    """A tiny checkpoint file in the official format."""
    path = tmp_path / "tiny.ckpt"
    torch.save({"state_dict": {"matcher.norm_f.weight": torch.arange(8, dtype=torch.float16)}}, path)
    return path.read_bytes()


@pytest.fixture
def drive(payload, monkeypatch, tmp_path):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), FakeDrive)
    server.payload, server.mode, server.log = payload, "form", []
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)
    monkeypatch.setenv(weights.GDRIVE_URL_ENV, f"http://127.0.0.1:{server.server_port}")
    yield server
    server.shutdown()
    server.server_close()


def _files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir()) if directory.exists() else []


# --------------------------------------------------------------------------------------------- cache dir


def test_cache_dir_honours_torch_home_and_xdg(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.hub, "_hub_dir", None)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert weights.cache_dir() == tmp_path / "th" / "hub" / "checkpoints" / "vmatcher_hloc"
    monkeypatch.delenv("TORCH_HOME")
    assert weights.cache_dir() == tmp_path / "xdg" / "torch" / "hub" / "checkpoints" / "vmatcher_hloc"


# --------------------------------------------------------------------------------------------- downloads


def test_download_through_confirm_form(drive, payload):
    path = weights.resolve_official("vmatcher-t", progress=False)
    assert path == weights.cache_dir() / "vmatcher-t_official.ckpt"
    assert path.read_bytes() == payload
    assert [p for p, _ in drive.log] == ["/uc", "/download"]
    assert drive.log[1][1] == {"id": T_ID, "export": "download", "confirm": "t", "uuid": "0f3c-uuid-42"}
    side = json.loads(weights.sidecar_path(path).read_text())
    assert side["size"] == len(payload) and side["sha256"] == hashlib.sha256(payload).hexdigest()
    assert side["source"] == f"gdrive:{T_ID}"
    assert _files(path.parent) == ["vmatcher-t_official.ckpt", "vmatcher-t_official.ckpt.json"]
    # later use: served from the cache, verified, no request
    assert weights.resolve_official("vmatcher-t") == path and len(drive.log) == 2


def test_download_old_endpoint_cookie_and_base_url_argument(drive, payload, monkeypatch):
    drive.mode = "cookie"
    monkeypatch.setenv(weights.GDRIVE_URL_ENV, "http://127.0.0.1:9")  # the argument wins over the env
    path = weights.resolve_official("vmatcher-t", base_url=f"http://127.0.0.1:{drive.server_port}/",
                                    progress=False)
    assert path.read_bytes() == payload
    assert [q.get("confirm") for _, q in drive.log] == [None, "TOK3n"]


def test_direct_download_and_cli(drive, payload, capsys):
    drive.mode = "direct"
    assert cli.main(["weights", "download", "T"]) == 0
    out = capsys.readouterr().out
    assert f"{len(payload)} bytes  sha256 {hashlib.sha256(payload).hexdigest()}" in out
    assert (weights.cache_dir() / "vmatcher-t_official.ckpt").read_bytes() == payload
    assert cli.main(["weights", "list"]) == 0
    out = capsys.readouterr().out
    assert str(weights.cache_dir() / "vmatcher-t_official.ckpt") in out
    assert f"B        vmatcher-b     no       yes       not downloaded (goes to {weights.official_path('B')})" in out
    assert "T-Bi     vmatcher-t-bi  no       none      -" in out


def test_corrupted_cache_is_detected_and_force_repairs(drive, payload):
    path = weights.resolve_official("vmatcher-t", progress=False)
    data = bytearray(payload)
    data[len(data) // 2] ^= 0xFF  # same size, other content
    path.write_bytes(bytes(data))
    with pytest.raises(WeightsDownloadError, match=r"does not match its recorded checksum .*sha256.*delete"):
        weights.resolve_official("vmatcher-t")
    path.write_bytes(payload[:-10])  # truncated
    with pytest.raises(WeightsDownloadError, match=rf"size {len(payload) - 10};"):
        weights.resolve_official("vmatcher-t")
    assert weights.resolve_official("vmatcher-t", force=True, progress=False).read_bytes() == payload
    assert weights.resolve_official("vmatcher-t") == path


def test_hand_placed_file_gets_a_sidecar(drive, payload):
    path = weights.cache_dir() / "vmatcher-t_official.ckpt"
    path.parent.mkdir(parents=True)
    path.write_bytes(payload)
    assert weights.resolve_official("vmatcher-t") == path and drive.log == []
    assert json.loads(weights.sidecar_path(path).read_text())["sha256"] == hashlib.sha256(payload).hexdigest()


@pytest.mark.parametrize("mode, pattern", [
    ("quota", r"page without a download link \(Google Drive - Quota exceeded"),
    ("truncated", r"could not download .*IncompleteRead|cut short"),
    ("html_file", r"sent an HTML page instead of the checkpoint"),
    ("error500", r"could not download the official VMatcher-T weights .*HTTP Error 500"),
])
def test_download_failures(drive, mode, pattern):
    drive.mode = mode
    with pytest.raises(WeightsDownloadError, match=pattern) as err:
        weights.resolve_official("vmatcher-t", progress=False)
    msg = str(err.value)
    assert f"https://drive.google.com/file/d/{T_ID}/view" in msg
    assert str(weights.cache_dir() / "vmatcher-t_official.ckpt") in msg and "\n" not in msg
    assert "weights='shipped'" in msg  # the offline alternative
    assert _files(weights.cache_dir()) == []  # no partial file left behind


def test_network_failure(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    with pytest.raises(WeightsDownloadError, match=r"could not download the official VMatcher-B weights.*"
                                                   r"refused.*download it by hand from https://drive.google.com"):
        weights.resolve_official("vmatcher-b", base_url=f"http://127.0.0.1:{port}", progress=False)
    assert _files(weights.cache_dir()) == []
    assert cli.main(["weights", "download", "B", "--url", f"http://127.0.0.1:{port}"]) == 2


def test_gdown_is_used_when_installed(monkeypatch, tmp_path, payload):
    calls = []

    def download(id, output, quiet):  # noqa: A002 - gdown's signature
        calls.append(id)
        Path(output).write_bytes(payload)
        return output

    monkeypatch.setitem(sys.modules, "gdown", types.SimpleNamespace(download=download))
    monkeypatch.delenv(weights.GDRIVE_URL_ENV, raising=False)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)
    path = weights.resolve_official("vmatcher-t", progress=False)
    assert calls == [T_ID] and path.read_bytes() == payload
    assert json.loads(weights.sidecar_path(path).read_text())["size"] == len(payload)


def test_no_official_bi_weights():
    with pytest.raises(CheckpointError, match=r"no official weights for VMatcher-T-Bi: only B, T were released"):
        weights.resolve_official("vmatcher-t-bi")


# --------------------------------------------------------------------------------------------- resolution


def test_resolve_weights(monkeypatch, tmp_path):
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path / "pkg_weights")
    assert weights.shipped_weights("T") is None
    with pytest.raises(ValueError, match="weights must be one of"):
        weights.resolve_weights("T", None)
    assert weights.resolve_weights("T", "random") is None
    with pytest.raises(CheckpointError, match=r"no shipped weights for VMatcher-T"):
        weights.resolve_weights("T", "shipped")
    shipped = tmp_path / "pkg_weights" / MODELS["T"].shipped.filename
    shipped.parent.mkdir()
    shipped.write_bytes(b"x")
    assert weights.resolve_weights("vmatcher-t", "shipped") == shipped
    assert weights.resolve_weights("T", "Shipped") == shipped
    monkeypatch.setattr(weights, "resolve_official", lambda name: tmp_path / f"{name}.official")
    assert weights.resolve_weights("B", "official") == tmp_path / "B.official"
    assert weights.resolve_weights("vmatcher-b", "official") == tmp_path / "vmatcher-b.official"
    assert weights.resolve_weights("vmatcher-b", str(shipped)) == shipped
    assert weights.resolve_weights("vmatcher-b", shipped) == shipped
    with pytest.raises(CheckpointError, match=r"nope\.ckpt: weights file not found"):
        weights.resolve_weights("vmatcher-b", tmp_path / "nope.ckpt")
    with pytest.raises(CheckpointError, match=r"'T' is a variant: pass variant='T'"):  # hloc-style weights="T"
        weights.resolve_weights("vmatcher-b", "t")


# --------------------------------------------------------------------------------------------- CLI info


def _t_checkpoint(path: Path) -> Path:
    state = {k: torch.zeros(s, dtype=torch.int64 if k.endswith("num_batches_tracked") else torch.float32)
             for k, s in official_layout(14).items()}
    return save_state_dict(state, path, meta={"note": "test"}, dtype=torch.float16)


def test_cli_info(tmp_path, capsys):
    path = _t_checkpoint(tmp_path / "t.pt")
    assert cli.main(["weights", "info", str(path), "--json", "--no-check"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["entries"] == 166 and report["parameters"] == 6_876_416
    assert report["variant"] == "vmatcher-t" and report["format"] == "vmatcher-hloc"
    assert report["dtypes"] == {"float16": 155, "int64": 11}
    assert report["file_size"] == path.stat().st_size
    assert report["meta"] == {"note": "test", "format": "vmatcher-hloc/1", "variant": "vmatcher-t"}
    assert cli.main(["weights", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "variant         vmatcher-t\n" in out and "entries         166\n" in out
    try:
        import vmatcher_hloc.model.matcher  # noqa: F401
    except ImportError:
        assert "strict_load     model not available" in out
    else:
        assert "strict_load     ok\n" in out  # zeros, but every key and shape fits VMatcher-T


def test_cli_info_corrupt_file(tmp_path, capsys):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(_t_checkpoint(tmp_path / "t.pt").read_bytes()[:5000])
    assert cli.main(["weights", "info", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("vmatcher-hloc weights: error: ") and f"{bad}: cannot read checkpoint" in err
