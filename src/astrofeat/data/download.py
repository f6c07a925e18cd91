"""Fetch an archive folder's files over HTTP(S) from its directory listing, resumably.

:func:`download_listing` reads the HTML listing at a URL (the form PDS and PSA archive servers and
``python -m http.server`` produce), follows the links to files in that folder (subfolders down to
``depth`` levels), and downloads each into a local folder:

- a file already present with the server's size (``Content-Length`` of a HEAD request) is skipped;
- a partial download (``<name>.part``) resumes with a ``Range: bytes=<n>-`` request; a server that
  answers 200 instead of 206 is read from the start;
- the finished file must have the announced size, else it stays ``.part`` and the error names it.
"""
from __future__ import annotations

import fnmatch
import os
import re
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from html.parser import HTMLParser
from pathlib import Path

_CHUNK = 1 << 20


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag, attrs) -> None:
        if tag.lower() == "a":
            for k, v in attrs:
                if k.lower() == "href" and v:
                    self.links.append(v)


@dataclass
class DownloadReport:
    downloaded: list[Path] = field(default_factory=list)
    resumed: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)


def listing_links(url: str, timeout: float = 30.0) -> tuple[list[str], list[str]]:
    """(file URLs, subfolder URLs) linked from the listing at ``url``, inside that folder only."""
    base = url if url.endswith("/") else url + "/"
    with urllib.request.urlopen(base, timeout=timeout) as r:
        html = r.read().decode(r.headers.get_content_charset() or "utf-8", errors="replace")
    p = _Links()
    p.feed(html)
    files, dirs = [], []
    for href in p.links:
        if href.startswith(("?", "#", "mailto:", "javascript:")):
            continue
        full = urllib.parse.urljoin(base, href)
        if not full.startswith(base) or full == base:
            continue  # parent folder, sort links, other sites
        (dirs if full.endswith("/") else files).append(full)
    return sorted(set(files)), sorted(set(dirs))


def _remote_size(url: str, timeout: float) -> int | None:
    req = urllib.request.Request(url, method="HEAD")
    with urllib.request.urlopen(req, timeout=timeout) as r:
        n = r.headers.get("Content-Length")
    return int(n) if n is not None else None


def download_file(url: str, dest: Path, timeout: float = 30.0) -> str:
    """Download ``url`` to ``dest``; returns ``downloaded``, ``resumed`` or ``skipped``. Raises
    ``OSError`` naming the URL when the size disagrees with the server's."""
    size = _remote_size(url, timeout)
    if dest.is_file() and size is not None and dest.stat().st_size == size:
        return "skipped"
    part = dest.with_name(dest.name + ".part")
    have = part.stat().st_size if part.is_file() else 0
    if size is not None and have > size:
        part.unlink()
        have = 0
    headers = {"Range": f"bytes={have}-"} if have else {}
    req = urllib.request.Request(url, headers=headers)
    status = "resumed" if have else "downloaded"
    with urllib.request.urlopen(req, timeout=timeout) as r:
        if have and r.status != 206:  # server ignored the range: start over
            have, status = 0, "downloaded"
        dest.parent.mkdir(parents=True, exist_ok=True)
        with open(part, "ab" if have else "wb") as f:
            while True:
                chunk = r.read(_CHUNK)
                if not chunk:
                    break
                f.write(chunk)
    got = part.stat().st_size
    if size is not None and got != size:
        raise OSError(f"{url}: received {got} bytes, the server announced {size}; kept {part} to resume")
    os.replace(part, dest)
    return status


def download_listing(url: str, dest: str | Path, pattern: str = "*", depth: int = 1,
                     timeout: float = 30.0) -> DownloadReport:
    """Download every file linked from the listing at ``url`` whose name matches ``pattern``
    (``fnmatch``) into ``dest``, keeping the subfolder layout, ``depth`` levels of subfolders deep."""
    dest = Path(dest)
    report = DownloadReport()
    base = url if url.endswith("/") else url + "/"
    todo = [(base, 0)]
    while todo:
        folder, level = todo.pop(0)
        try:
            files, dirs = listing_links(folder, timeout)
        except (urllib.error.URLError, OSError) as e:
            report.failed.append((folder, f"listing unreadable: {e}"))
            continue
        if level < depth:
            todo.extend((d, level + 1) for d in dirs)
        for f in files:
            rel = urllib.parse.unquote(f[len(base):])
            name = rel.rsplit("/", 1)[-1]
            if not fnmatch.fnmatch(name, pattern) or re.search(r"(^|/)\.\.?(/|$)", rel):
                continue
            target = dest / rel
            try:
                status = download_file(f, target, timeout)
            except (urllib.error.URLError, OSError) as e:
                report.failed.append((f, str(e)))
                continue
            getattr(report, status).append(target)
    return report
