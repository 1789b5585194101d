"""Weights by name: cache folder, download on first use through a loopback HTTP server."""
from __future__ import annotations

import argparse
import hashlib
import http.server
import os
import re
import socket
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest
import torch

from backbone import weights
from backbone.checkpoint import read_checkpoint
from backbone.weights import (
    KNOWN_WEIGHTS,
    DownloadError,
    cached_path,
    default_cache_dir,
    download_file,
    resolve_weights,
)
from mast3r_sfm_dpp import cli
from mast3r_sfm_dpp.core.errors import UserError

FILENAME = "checkpoint-dg+visym.pth"


@dataclass
class Server:
    """What a loopback server serves and how it misbehaves; ``requests`` logs the Range headers."""

    body: bytes
    truncate: str = "never"
    """'never', 'first' (first response cut in half) or 'always'."""
    ranges: bool = True
    """Honour ``Range: bytes=N-`` with 206 answers."""
    length: bool = True
    """Send Content-Length."""
    status: int = 200
    requests: list = field(default_factory=list)
    url: str = ""


class _Handler(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 (http.server API)
        spec: Server = self.server.spec
        spec.requests.append(self.headers.get("Range"))
        if spec.status != 200:
            self.send_error(spec.status)
            return
        start = 0
        match = re.fullmatch(r"bytes=(\d+)-", self.headers.get("Range") or "")
        if match and spec.ranges:
            start = int(match.group(1))
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(spec.body) - 1}/{len(spec.body)}")
        else:
            self.send_response(200)
        part = spec.body[start:]
        if spec.length:
            self.send_header("Content-Length", str(len(part)))
        self.end_headers()
        cut = spec.truncate == "always" or (spec.truncate == "first" and len(spec.requests) == 1)
        self.wfile.write(part[: len(part) // 2] if cut else part)

    def log_message(self, *args):
        pass


@pytest.fixture
def serve():
    """Factory: ``serve(body, **behaviour) -> Server`` listening on 127.0.0.1; all shut down afterwards."""
    running = []

    def start(body: bytes, **behaviour) -> Server:
        spec = Server(body, **behaviour)
        httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
        httpd.spec = spec
        thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        thread.start()
        running.append((httpd, thread))
        spec.url = f"http://127.0.0.1:{httpd.server_address[1]}/{FILENAME}"
        return spec

    yield start
    for httpd, thread in running:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


@pytest.fixture(scope="module")
def payload(tmp_path_factory) -> bytes:
    """A small checkpoint in the official layout (a few hundred kB)."""
    path = tmp_path_factory.mktemp("payload") / "small.pth"
    generator = torch.Generator().manual_seed(0)
    torch.save({"model": {"w": torch.randn(300, 256, generator=generator)},
                "args": argparse.Namespace(model="AsymmetricMASt3R(enc_depth=1)"), "epoch": 2}, path)
    return path.read_bytes()


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """An empty cache folder selected through the environment variable."""
    root = tmp_path / "cache"
    monkeypatch.setenv(weights.CACHE_ENV, str(root))
    return root


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


# ---------------------------------------------------------------------- table and cache folder
def test_known_names_and_published_addresses():
    hf = "https://huggingface.co/doppelgangers25/doppelgangers_plusplus/resolve/main/"
    assert {n: (w.filename, w.url) for n, w in KNOWN_WEIGHTS.items()} == {
        "dgpp": ("checkpoint-dg+visym.pth", hf + "checkpoint-dg+visym.pth"),
        "dgpp-dg": ("checkpoint-dg.pth", hf + "checkpoint-dg.pth"),
        "mast3r": ("MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth",
                   "https://download.europe.naverlabs.com/ComputerVision/MASt3R/"
                   "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth"),
    }
    assert [w.url_env for w in KNOWN_WEIGHTS.values()] == [
        "MAST3R_SFM_DPP_URL_DGPP", "MAST3R_SFM_DPP_URL_DGPP_DG", "MAST3R_SFM_DPP_URL_MAST3R"]


def test_cache_folder_precedence(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv(weights.CACHE_ENV, raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "mast3r_sfm_dpp"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "mast3r_sfm_dpp"
    monkeypatch.setenv(weights.CACHE_ENV, str(tmp_path / "own"))
    assert default_cache_dir() == tmp_path / "own"
    assert cached_path("dgpp-dg") == tmp_path / "own" / "checkpoint-dg.pth"
    assert cached_path("dgpp-dg", tmp_path / "arg") == tmp_path / "arg" / "checkpoint-dg.pth"


def test_paths_are_returned_as_is_and_unknown_names_listed(tmp_path, cache):
    path = tmp_path / "mine.pth"
    path.write_bytes(b"x")
    assert resolve_weights(path) == path and resolve_weights(str(path)) == path
    with pytest.raises(UserError, match="not found.*dgpp, dgpp-dg, mast3r") as err:
        resolve_weights("dgp")
    assert "dgp" in str(err.value)
    with pytest.raises(UserError, match="not a file"):
        resolve_weights(tmp_path)


# ---------------------------------------------------------------------- downloads
def test_download_on_first_use_then_cache_hit(serve, payload, cache, monkeypatch, capsys):
    server = serve(payload)
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", server.url)
    renames = []
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", lambda src, dst: (renames.append((Path(src), Path(dst))),
                                                         real_replace(src, dst))[1])

    path = resolve_weights("dgpp")
    assert path == cache / FILENAME and path.read_bytes() == payload
    assert server.requests == [None]
    (src, dst), = renames
    assert dst == path and src.parent == cache and src.name.startswith(f".{FILENAME}.") and src.suffix == ".part"
    assert _files(cache) == [FILENAME]
    assert FILENAME in capsys.readouterr().err  # the progress bar is labelled with the file
    assert read_checkpoint(path)[2].layout == "official"

    assert resolve_weights("dgpp") == path  # cache hit: no new request
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", f"http://127.0.0.1:{_closed_port()}/{FILENAME}")
    assert resolve_weights("dgpp", download=False) == path  # and offline
    assert server.requests == [None]


def test_download_without_progress_bar(serve, payload, cache, monkeypatch, capsys):
    """``progress=False`` (``-q``, the library's ``progress`` options) silences the download's bar."""
    server = serve(payload)
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", server.url)
    assert resolve_weights("dgpp", progress=False).read_bytes() == payload
    assert FILENAME not in capsys.readouterr().err and server.requests == [None]


@pytest.mark.slow
@pytest.mark.parametrize("ranges", [True, False])
def test_truncated_transfer_is_detected_and_resumed(serve, payload, cache, monkeypatch, ranges):
    server = serve(payload, truncate="first", ranges=ranges)
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", server.url)
    path = resolve_weights("dgpp")
    assert hashlib.sha256(path.read_bytes()).hexdigest() == hashlib.sha256(payload).hexdigest()
    assert server.requests == [None, f"bytes={len(payload) // 2}-"]
    assert _files(cache) == [FILENAME]


def test_truncation_without_content_length_is_detected_by_known_size(serve, payload, cache, monkeypatch):
    server = serve(payload, truncate="first", length=False)
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", server.url)
    monkeypatch.setitem(KNOWN_WEIGHTS, "dgpp", replace(KNOWN_WEIGHTS["dgpp"], size=len(payload)))
    assert resolve_weights("dgpp").read_bytes() == payload
    assert len(server.requests) == 2


def test_always_truncated_transfer_is_reported_without_partial_file(serve, payload, tmp_path):
    server = serve(payload, truncate="always")
    target = tmp_path / "cache" / FILENAME
    with pytest.raises(DownloadError) as err:
        download_file(server.url, target, tries=3, backoff=0)
    message = str(err.value)
    assert "incomplete after 3 tries" in message and server.url in message and str(target) in message
    assert len(server.requests) == 3
    assert _files(target.parent) == []


def test_offline_error_names_url_and_target(cache, monkeypatch):
    url = f"http://127.0.0.1:{_closed_port()}/{FILENAME}"
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", url)
    with pytest.raises(DownloadError) as err:
        resolve_weights("dgpp")
    message = str(err.value)
    assert url in message and str(cache / FILENAME) in message and "refused" in message.lower()
    assert "--weights FILE" in message  # the way out without the network, beside the cache path
    assert _files(cache) == []


def test_not_cached_without_download_says_where_to_put_the_file(cache, monkeypatch):
    with pytest.raises(DownloadError) as err:
        resolve_weights("mast3r", download=False)
    assert KNOWN_WEIGHTS["mast3r"].url in str(err.value)
    assert str(cache / KNOWN_WEIGHTS["mast3r"].filename) in str(err.value)


def test_sha256_is_verified(serve, payload, cache, monkeypatch):
    server = serve(payload)
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", server.url)
    spec = KNOWN_WEIGHTS["dgpp"]
    monkeypatch.setitem(KNOWN_WEIGHTS, "dgpp", replace(spec, sha256="0" * 64))
    with pytest.raises(DownloadError, match="SHA-256") as err:
        resolve_weights("dgpp")
    assert hashlib.sha256(payload).hexdigest() in str(err.value)
    assert _files(cache) == []
    monkeypatch.setitem(KNOWN_WEIGHTS, "dgpp", replace(spec, sha256=hashlib.sha256(payload).hexdigest().upper()))
    assert resolve_weights("dgpp").read_bytes() == payload


def test_sha256_mismatch_after_download_keeps_no_file_and_no_sidecar(serve, payload, cache, monkeypatch):
    server = serve(payload[:-1] + bytes([payload[-1] ^ 1]))  # one flipped bit on the way
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", server.url)
    monkeypatch.setitem(KNOWN_WEIGHTS, "dgpp", replace(KNOWN_WEIGHTS["dgpp"],
                                                       sha256=hashlib.sha256(payload).hexdigest()))
    with pytest.raises(DownloadError, match="SHA-256 of the download"):
        resolve_weights("dgpp")
    assert _files(cache) == []


def test_cached_weights_are_verified_once_then_trusted_by_their_sidecar(serve, payload, cache, monkeypatch):
    """First use hashes the cached file and records it; later uses do not hash again; a cached file whose bytes
    changed (other mtime) is hashed again and, failing, downloaded again."""
    server = serve(payload)
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", server.url)
    digest = hashlib.sha256(payload).hexdigest()
    monkeypatch.setitem(KNOWN_WEIGHTS, "dgpp", replace(KNOWN_WEIGHTS["dgpp"], size=len(payload), sha256=digest))
    hashed = []
    real = weights.file_sha256
    monkeypatch.setattr(weights, "file_sha256", lambda path: hashed.append(Path(path).name) or real(path))
    target = cached_path("dgpp")
    target.parent.mkdir(parents=True)
    target.write_bytes(payload)  # put there by hand: never verified
    assert resolve_weights("dgpp") == target and hashed == [FILENAME] and server.requests == []
    assert weights.verified_sidecar(target).is_file()
    assert resolve_weights("dgpp") == target and hashed == [FILENAME]  # trusted: no second hash
    damaged = bytearray(payload)
    damaged[len(damaged) // 2] ^= 0xFF  # same size, other content
    target.write_bytes(bytes(damaged))
    os.utime(target, ns=(target.stat().st_atime_ns, target.stat().st_mtime_ns + 10**9))
    assert resolve_weights("dgpp").read_bytes() == payload  # hashed, refused, downloaded again
    assert server.requests == [None] and len(hashed) == 3
    assert resolve_weights("dgpp") == target and len(hashed) == 3  # the download was recorded too


def test_none_skips_the_checks_of_an_entry(serve, payload, cache, monkeypatch):
    target = cached_path("dgpp")
    target.parent.mkdir(parents=True)
    target.write_bytes(b"anything")
    monkeypatch.setitem(KNOWN_WEIGHTS, "dgpp", replace(KNOWN_WEIGHTS["dgpp"], size=None, sha256=None))
    assert resolve_weights("dgpp", download=False) == target
    assert not weights.verified_sidecar(target).exists()


def test_known_size_is_verified(serve, payload, tmp_path):
    server = serve(payload)
    with pytest.raises(DownloadError, match=f"offers {len(payload)} bytes, expected {len(payload) + 1}"):
        download_file(server.url, tmp_path / FILENAME, size=len(payload) + 1)
    assert _files(tmp_path) == []


def test_http_error_is_reported_without_retry(serve, payload, tmp_path):
    server = serve(payload, status=404)
    with pytest.raises(DownloadError, match="HTTP 404"):
        download_file(server.url, tmp_path / FILENAME, backoff=0)
    assert len(server.requests) == 1 and _files(tmp_path) == []


def test_reference_checkpoint_downloads_intact(serve, tiny_checkpoint, reference_entries, cache, monkeypatch):
    body = tiny_checkpoint.read_bytes()
    server = serve(body, truncate="first")
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP", server.url)
    path = resolve_weights("dgpp")
    assert hashlib.sha256(path.read_bytes()).digest() == hashlib.sha256(body).digest()
    state, config, info = read_checkpoint(path)
    assert set(state) == set(reference_entries) and config.add_dg_pred_head and info.layout == "official"


# ---------------------------------------------------------------------- CLI
def test_cli_download_path_list(serve, payload, tmp_path, monkeypatch, capsys):
    server = serve(payload)
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_DGPP_DG", server.url)
    folder = tmp_path / "c"
    assert cli.main(["weights", "path", "dgpp-dg", "--cache-dir", str(folder)]) == 1
    assert capsys.readouterr().out.strip() == str(folder / "checkpoint-dg.pth")
    assert cli.main(["-q", "weights", "download", "dgpp-dg", "--cache-dir", str(folder)]) == 0
    assert capsys.readouterr().out.strip() == str(folder / "checkpoint-dg.pth")
    assert (folder / "checkpoint-dg.pth").read_bytes() == payload
    assert cli.main(["weights", "path", "dgpp-dg", "--cache-dir", str(folder)]) == 0
    capsys.readouterr()
    assert cli.main(["weights", "list", "--cache-dir", str(folder)]) == 0
    listing = capsys.readouterr().out
    assert re.search(r"^dgpp-dg\s+cached\s+" + re.escape(server.url), listing, re.M)
    assert re.search(r"^mast3r\s+not downloaded", listing, re.M)


def test_cli_offline_is_a_clean_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MAST3R_SFM_DPP_URL_MAST3R", f"http://127.0.0.1:{_closed_port()}/x.pth")
    assert cli.main(["weights", "download", "mast3r", "--cache-dir", str(tmp_path)]) == DownloadError.exit_code
    err = capsys.readouterr().err
    assert str(tmp_path / KNOWN_WEIGHTS["mast3r"].filename) in err and "--weights FILE" in err
