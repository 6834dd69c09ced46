"""Download the public data files (:data:`~h2df_training.data_files.DATA_FILES`): resumable, checked, atomic.

Each file is downloaded into ``NAME.part`` beside its final path. A download that stops (a cut connection, a
server error, Ctrl-C) keeps what arrived in the ``.part``, and the next fetch asks only for the rest (an HTTP
Range request; a server that ignores it sends the whole file again). A complete ``.part`` is checked against
the file's published SHA-256: on a match it is renamed onto the final path in one step, so the final path
never holds a partial or unchecked file; on a mismatch it is deleted.
"""

from __future__ import annotations

import http.client
import os
import pathlib
import urllib.error
import urllib.parse
import urllib.request

from h2df_common.artifact import file_sha256
from tqdm import tqdm

from h2df_training.data_files import FETCH_COMMAND, DataFile

BASE_URL_VARIABLE = "H2DF_DATA_URL"
"""Environment variable naming a server that holds the data in the data folder's layout (see :func:`source_url`)."""

TIMEOUT_S = 60.0
"""Longest wait for the server to answer or send the next bytes."""

_CHUNK = 1 << 16


class FetchError(Exception):
    """A file could not be fetched; the message names it and says what to do."""


def source_url(file: DataFile, base_url: str | None) -> str:
    """Where ``file`` is downloaded from: ``BASE_URL/PATH`` (its path in the data folder) when a base URL is
    given, else its public repository."""
    if base_url:
        return f"{base_url.rstrip('/')}/{urllib.parse.quote(file.path)}"
    return file.public_url()


def fetch_file(file: DataFile, data_dir: pathlib.Path, base_url: str | None = None,
               timeout_s: float = TIMEOUT_S) -> bool:
    """Make ``data_dir / file.path`` the verified published file; return whether it had to be downloaded.

    A file already there with the published SHA-256 is kept; any other is replaced. Raises
    :class:`FetchError` when the download fails (what arrived stays in the ``.part`` for the next fetch)
    or its SHA-256 differs from the published one (the ``.part`` is deleted); the final path is then
    left as it was.
    """
    final = data_dir / file.path
    if final.is_file() and file_sha256(final) == file.sha256:
        return False
    final.parent.mkdir(parents=True, exist_ok=True)
    part = final.with_name(final.name + ".part")
    url = source_url(file, base_url)
    _download(file, url, part, timeout_s)
    digest = file_sha256(part)
    if digest != file.sha256:
        part.unlink()
        raise FetchError(f"{file.path}: the download from {url} has SHA-256 {digest}, not the published "
                         f"{file.sha256}; deleted it. Run `{FETCH_COMMAND}` again; if this recurs, that server "
                         f"serves another file than the published one")
    os.replace(part, final)
    return True


def _download(file: DataFile, url: str, part: pathlib.Path, timeout_s: float) -> None:
    """Append the rest of ``url`` to ``part`` (all of it if ``part`` is absent); stop once ``file.size`` bytes
    are there. ``FetchError`` if the server refuses or the connection ends before the response is complete."""
    have = part.stat().st_size if part.exists() else 0
    if have == file.size:   # complete, from a fetch stopped before its check
        return
    if have > file.size:
        part.unlink()
        have = 0
    request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    resume = f"; run `{FETCH_COMMAND}` again to resume it"
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            if response.status == 206:   # the rest, as asked
                mode = "ab"
            else:   # the whole file (a first download, or a server without Range support)
                mode, have = "wb", 0
            length = response.headers.get("Content-Length")
            expected = have + int(length) if length is not None else file.size
            with open(part, mode) as out, tqdm(total=file.size, initial=have, desc=file.path, unit="B",
                                               unit_scale=True, unit_divisor=1024, leave=False,
                                               disable=None) as bar:
                while have < file.size and (chunk := response.read(min(_CHUNK, file.size - have))):
                    out.write(chunk)
                    have += len(chunk)
                    bar.update(len(chunk))
    except urllib.error.HTTPError as error:
        if error.code == 416:   # the server's file is shorter than the .part: not the published one
            part.unlink()
        raise FetchError(f"{file.path}: {url} answered HTTP {error.code} {error.reason}; run `{FETCH_COMMAND}` "
                         "again later, or fetch from another server with --base-url") from None
    except urllib.error.URLError as error:
        raise FetchError(f"{file.path}: cannot reach {url} ({error.reason}); check the network and run "
                         f"`{FETCH_COMMAND}` again, or fetch from another server with --base-url") from None
    except (OSError, http.client.HTTPException) as error:   # a reset connection, a timeout, a bad response
        raise FetchError(f"{file.path}: the download from {url} broke off after {have:,} of {file.size:,} "
                         f"bytes ({error or type(error).__name__}){resume}") from None
    if have < min(expected, file.size):
        raise FetchError(f"{file.path}: the connection to {url} closed after {have:,} of {file.size:,} bytes"
                         f"{resume}")

