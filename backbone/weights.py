"""Released weights by name: one table, a cache folder, and a download on first use.

``resolve_weights('dgpp')`` returns the cached file, downloading it first if needed (stdlib
``urllib``, progress bar, temporary file renamed when complete and verified). Any other argument
is a file path and is returned as is. Cache folder: ``$MAST3R_SFM_DPP_CACHE``, else
``$XDG_CACHE_HOME/mast3r_sfm_dpp``, else ``~/.cache/mast3r_sfm_dpp``. Each name's URL can be
replaced for a mirror with ``MAST3R_SFM_DPP_URL_<NAME>`` (``-`` written as ``_``, e.g.
``MAST3R_SFM_DPP_URL_DGPP_DG``).

Verification: an entry's ``size`` and ``sha256`` are checked after every download and on the first use of a
cached file; a field left ``None`` skips its check (the official entries have none: their published sizes
and hashes could not be fetched here). A cached file that passed is recorded in a sidecar
``<file>.verified`` (its size, modification time and SHA-256), so a 1 GB file is hashed once, not on every
run; a file that changes afterwards (other size or time) is hashed again. A cached file that fails is
downloaded again. Checkpoints are also CRC-checked before loading (:mod:`backbone.checkpoint`).
"""
from __future__ import annotations

import http.client
import importlib.metadata
import json
import logging
import os
import re
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from backbone.errors import UserError
from backbone.files import file_sha256
from backbone.progress import progress_bar

log = logging.getLogger(__name__)

CACHE_ENV = "MAST3R_SFM_DPP_CACHE"
"""Environment variable naming the cache folder."""
URL_ENV_PREFIX = "MAST3R_SFM_DPP_URL_"
"""Prefix of the per-name URL override variables."""

_HF = "https://huggingface.co/doppelgangers25/doppelgangers_plusplus/resolve/main/"
_NAVER = "https://download.europe.naverlabs.com/ComputerVision/MASt3R/"
_CHUNK = 1 << 20


class DownloadError(UserError):
    """Weights that could not be fetched or failed verification."""


@dataclass(frozen=True)
class KnownWeights:
    """A released checkpoint that can be fetched by name."""

    name: str
    """Short name used on the command line, e.g. ``'dgpp'``."""
    filename: str
    """File name in the cache folder."""
    url: str
    """Published download address (see :attr:`url_env` for mirrors)."""
    description: str
    """One line for ``weights list``."""
    size: int | None = None
    """Size in bytes, verified after download and on first use when set; ``None`` skips the check (the
    official sizes are unknown here: the files could not be fetched)."""
    sha256: str | None = None
    """SHA-256 (hex), verified after download and on first use (then cached, see the module docstring) when
    set; ``None`` skips the check."""

    @property
    def url_env(self) -> str:
        """Environment variable that replaces :attr:`url` (mirrors, tests)."""
        return URL_ENV_PREFIX + re.sub(r"\W", "_", self.name).upper()

    def effective_url(self) -> str:
        """The URL actually used: the override variable if set, else :attr:`url`."""
        return os.environ.get(self.url_env) or self.url


KNOWN_WEIGHTS: dict[str, KnownWeights] = {w.name: w for w in (
    KnownWeights("dgpp", "checkpoint-dg+visym.pth", _HF + "checkpoint-dg+visym.pth",
                 "Doppelgangers++ (MASt3R ViT-L/512 + classifier heads), trained on Doppelgangers + VisymScenes"),
    KnownWeights("dgpp-dg", "checkpoint-dg.pth", _HF + "checkpoint-dg.pth",
                 "Doppelgangers++ (MASt3R ViT-L/512 + classifier heads), trained on Doppelgangers only"),
    KnownWeights("mast3r", "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth",
                 _NAVER + "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth",
                 "plain MASt3R ViT-L/512 (no classifier heads: cannot score pairs)"),
)}
"""The released weights, by name."""


def default_cache_dir() -> Path:
    """``$MAST3R_SFM_DPP_CACHE``, else ``$XDG_CACHE_HOME/mast3r_sfm_dpp``, else ``~/.cache/mast3r_sfm_dpp``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "mast3r_sfm_dpp"


def known_weights(name: str) -> KnownWeights:
    """The table entry for ``name``; :class:`UserError` listing the known names otherwise."""
    try:
        return KNOWN_WEIGHTS[name]
    except KeyError:
        raise UserError(f"unknown weights name {name!r}; known names: {', '.join(KNOWN_WEIGHTS)}") from None


def cached_path(name: str, cache_dir: str | os.PathLike | None = None) -> Path:
    """Where the weights ``name`` live in the cache (whether or not they are there yet)."""
    return Path(cache_dir or default_cache_dir()) / known_weights(name).filename


def resolve_weights(name_or_path: str | os.PathLike, cache_dir: str | os.PathLike | None = None,
                    download: bool = True, progress: bool = True) -> Path:
    """Path of the weights given by a known name (cached, downloaded on first use) or by a file path.

    Known names take precedence over files of the same name in the working directory. With
    ``download=False`` a known name that is not cached is an error saying where to put the file. ``progress``:
    the download's progress bar.
    """
    key = str(name_or_path)
    if key not in KNOWN_WEIGHTS:
        path = Path(name_or_path).expanduser()
        if path.is_file():
            return path
        if path.exists():
            raise UserError(f"{path}: weights path is not a file")
        raise UserError(f"{path}: weights file not found (and not a known name: {', '.join(KNOWN_WEIGHTS)})")
    spec = KNOWN_WEIGHTS[key]
    target = cached_path(key, cache_dir)
    if target.is_file():
        problem = cached_file_problem(target, spec)
        if problem is None:
            log.debug("weights %r: cache hit %s", key, target)
            return target
        log.warning("%s %s: downloading again", target, problem)
    url = spec.effective_url()
    hint = (f"(or pass --weights FILE with a copy you already have; set {spec.url_env} to use a mirror, or "
            f"{CACHE_ENV} to use another cache folder)")
    if not download:
        raise DownloadError(f"weights {key!r} are not in the cache: download {url} by hand and put it at "
                            f"{target} {hint}")
    path = download_file(url, target, size=spec.size, sha256=spec.sha256, hint=hint, progress=progress)
    if spec.sha256 is not None:
        _record_verified(path, spec.sha256.lower())
    return path


def verified_sidecar(path: str | os.PathLike) -> Path:
    """The file recording that ``path`` passed its SHA-256 check: ``<path>.verified``."""
    path = Path(path)
    return path.with_name(path.name + ".verified")


def _stamp(path: Path) -> dict:
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _record_verified(path: Path, sha256: str) -> None:
    """Write the sidecar of ``path`` (best effort: a read-only cache only costs a hash on the next run)."""
    try:
        verified_sidecar(path).write_text(json.dumps({**_stamp(path), "sha256": sha256}))
    except OSError as exc:
        log.debug("could not record the verification of %s (%s)", path, exc)


def cached_file_problem(path: Path, spec: KnownWeights) -> str | None:
    """Why the cached file ``path`` is not the weights ``spec`` (size, then SHA-256), or ``None`` if it is.

    The SHA-256 is computed only when the sidecar does not vouch for this very file (same size and
    modification time, same expected hash); a pass is recorded in the sidecar.
    """
    size = path.stat().st_size
    if spec.size is not None and size != spec.size:
        return f"has {size} bytes, expected {spec.size}"
    if spec.sha256 is None:
        return None
    expected = spec.sha256.lower()
    try:
        record = json.loads(verified_sidecar(path).read_text())
    except (OSError, ValueError):
        record = None
    if isinstance(record, dict) and record == {**_stamp(path), "sha256": expected}:
        return None
    digest = file_sha256(path)
    if digest != expected:
        verified_sidecar(path).unlink(missing_ok=True)
        return f"has SHA-256 {digest}, expected {expected}"
    _record_verified(path, expected)
    return None


def download_file(url: str, target: str | os.PathLike, size: int | None = None, sha256: str | None = None,
                  tries: int = 3, timeout: float = 60.0, backoff: float = 1.0, hint: str = "",
                  progress: bool = True) -> Path:
    """Download ``url`` to ``target`` through a temporary file in the same folder.

    The transfer is checked against the server's Content-Length (or Content-Range) and the
    known ``size``; a short transfer is resumed with an HTTP Range request (or restarted when the
    server ignores ranges), at most ``tries`` attempts ``backoff * attempt`` seconds apart. The
    file appears under ``target`` only when complete and, if ``sha256`` is given, verified. ``progress``: the
    progress bar of the transfer.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
    tmp = Path(tmp_name)
    log.info("downloading %s -> %s", url, target)
    try:
        with os.fdopen(fd, "wb") as out:
            _transfer(url, out, target, size, tries, timeout, backoff, hint, progress)
            out.flush()
            os.fsync(out.fileno())
        digest = file_sha256(tmp)
        if sha256 is not None and digest != sha256.lower():
            raise DownloadError(f"{url}: SHA-256 of the download is {digest}, expected {sha256}; the file was "
                                f"discarded. Retry, or put a verified copy at {target} {hint}".rstrip())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    log.info("saved %s (%d bytes, sha256 %s)", target, target.stat().st_size, digest)
    return target


def _transfer(url: str, out, target: Path, size: int | None, tries: int, timeout: float, backoff: float,
              hint: str, progress: bool) -> None:
    """Fill the open file ``out`` with the body of ``url``, resuming short transfers."""
    manual = f"download {url} by hand and put it at {target} {hint}".rstrip()
    failure = ""
    for attempt in range(1, tries + 1):
        if attempt > 1:
            log.warning("download of %s interrupted (%s); retry %d of %d", url, failure, attempt - 1, tries - 1)
            time.sleep(backoff * (attempt - 1))
        have = out.tell()
        headers = {"User-Agent": f"mast3r_sfm_dpp/{_package_version()}"}
        if have:
            headers["Range"] = f"bytes={have}-"
        try:
            with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=timeout) as resp:
                start, total = _body_span(resp, have)
                if start == 0:
                    out.seek(0)
                    out.truncate()
                if size is not None and total is not None and total != size:
                    raise DownloadError(f"{url}: the server offers {total} bytes, expected {size}; {manual}")
                _copy_body(resp, out, start, total, target.name, progress)
        except urllib.error.HTTPError as exc:
            if exc.code == 416 and have:  # our partial file is unusable: start again
                out.seek(0)
                out.truncate()
            if (exc.code == 416 and have) or exc.code >= 500:
                failure = f"HTTP {exc.code} {exc.reason}"
                continue
            raise DownloadError(f"could not download {url}: HTTP {exc.code} {exc.reason}; {manual}") from None
        except urllib.error.URLError as exc:
            raise DownloadError(f"could not download {url} (offline or unreachable?): {exc.reason}; "
                                f"{manual}") from None
        except (OSError, http.client.HTTPException) as exc:
            failure = f"{type(exc).__name__}: {exc}"
            continue
        expected = total if total is not None else size
        got = out.tell()
        if expected is None or got == expected:
            if expected is None:
                log.warning("%s: the server sent no length and no size is known: cannot check completeness", url)
            return
        if got > expected:
            raise DownloadError(f"{url}: received {got} bytes, more than the expected {expected}; {manual}")
        failure = f"transfer ended after {got} of {expected} bytes"
    raise DownloadError(f"could not download {url}: incomplete after {tries} tries ({failure}); the partial file "
                        f"was discarded. Retry later or {manual}")


def _body_span(resp, have: int) -> tuple[int, int | None]:
    """``(offset of the first body byte in the file, total file size or None)`` of a response."""
    length = resp.headers.get("Content-Length")
    if resp.status == 206:
        m = re.fullmatch(r"bytes (\d+)-\d+/(\d+|\*)", resp.headers.get("Content-Range", "").strip())
        if not m or int(m.group(1)) != have:
            raise DownloadError(f"{resp.url}: unusable answer to a range request "
                                f"(Content-Range {resp.headers.get('Content-Range')!r})")
        total = None if m.group(2) == "*" else int(m.group(2))
        return have, total if total is not None or length is None else have + int(length)
    return 0, int(length) if length is not None else None


def _copy_body(resp, out, start: int, total: int | None, label: str, progress: bool) -> None:
    with progress_bar(total=total, initial=start, unit="B", unit_scale=True, unit_divisor=1024, desc=label,
                      leave=False, enabled=progress) as bar:
        while chunk := resp.read(_CHUNK):
            out.write(chunk)
            bar.update(len(chunk))


def _package_version() -> str:
    """The installed distribution's version (read from its metadata: this package imports no pipeline code)."""
    try:
        return importlib.metadata.version("mast3r_sfm_dpp")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"
