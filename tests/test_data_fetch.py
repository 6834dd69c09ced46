"""`h2df data fetch` against a real HTTP server on loopback, where h2df looks for the data, and the demo without it.

The server serves copies of the real data files in the data folder's layout; it can cut a response short, answer
with an error, or ignore Range requests, as real servers and networks do.
"""

from __future__ import annotations

import http.server
import os
import pathlib
import shutil
import subprocess
import threading
import urllib.parse

import pytest

from h2df_training import cli, data_files
from h2df_training.data_files import DATA_FILES, TEST_502, default_data_dir, user_data_dir

REPO = pathlib.Path(__file__).resolve().parents[1]
CUT_AFTER = 1_000_000
"""Bytes of Test_502 (3.4 MB) the server sends before it drops the connection, in the cut-connection cases."""
MODEL = "matlab_reference_model/Par_2024_0008_0008_0271.mat"


class DataServer(http.server.ThreadingHTTPServer):
    """Serves ``root`` over HTTP/1.0 with Range support; ``cut_after``, ``fail`` and ``ranges`` make it misbehave."""

    def __init__(self, root: pathlib.Path):
        super().__init__(("127.0.0.1", 0), DataHandler)
        self.root = root
        self.ranges = True
        """Whether a Range request gets the rest (206), or the whole file (200) as from a server without Range."""
        self.cut_after: dict[str, int] = {}
        """path -> bytes to send of the next response for it before closing the connection (once)."""
        self.fail: dict[str, int] = {}
        """path -> HTTP status to answer instead of the file."""
        self.requests: list[tuple[str, str | None]] = []
        """(path, Range header) of every request, in order."""

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/h2df"


class DataHandler(http.server.BaseHTTPRequestHandler):
    server: DataServer

    def do_GET(self) -> None:  # noqa: N802 (the http.server name)
        path = urllib.parse.unquote(self.path).removeprefix("/h2df/")
        byte_range = self.headers.get("Range")
        self.server.requests.append((path, byte_range))
        if path in self.server.fail:
            self.send_error(self.server.fail[path])
            return
        file = self.server.root / path
        if not file.is_file():
            self.send_error(404)
            return
        data = file.read_bytes()
        start = int(byte_range.removeprefix("bytes=").removesuffix("-")) if byte_range and self.server.ranges else 0
        body = data[start:]
        self.send_response(206 if start else 200)
        if start:
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body[:self.server.cut_after.pop(path, len(body))])

    def log_message(self, *args) -> None:   # keep the test output quiet
        pass


@pytest.fixture()
def server(engine_data_dir, tmp_path):
    """A loopback HTTP server holding a copy of the real data folder (tmp_path/served), stopped afterwards."""
    served = tmp_path / "served"
    for file in DATA_FILES:
        (served / file.path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(engine_data_dir / file.path, served / file.path)
    data_server = DataServer(served)
    thread = threading.Thread(target=data_server.serve_forever, daemon=True)
    thread.start()
    yield data_server
    data_server.shutdown()
    data_server.server_close()


@pytest.fixture()
def user_home(tmp_path, monkeypatch):
    """An empty user data home (XDG_DATA_HOME) and no H2DF_DATA_DIR: what a new user has."""
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(data_files.DATA_DIR_VARIABLE, raising=False)
    return tmp_path / "xdg"


def fetch(server: DataServer, *options: str) -> int:
    return cli.main(["data", "fetch", "--base-url", server.url, *options])


def assert_same_files(folder: pathlib.Path, reference: pathlib.Path) -> None:
    for file in DATA_FILES:
        assert (folder / file.path).read_bytes() == (reference / file.path).read_bytes(), file.path


def leftovers(folder: pathlib.Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*.part"))


def test_the_recorded_checksums_are_those_of_the_published_files(engine_data_dir):
    from h2df_common.artifact import file_sha256

    for file in DATA_FILES:
        path = engine_data_dir / file.path
        assert (file_sha256(path), path.stat().st_size) == (file.sha256, file.size), file.path
        assert file.public_url().startswith(f"https://raw.githubusercontent.com/{file.repository}/{file.commit}/")


def test_fetch_fills_the_user_folder_where_h2df_then_finds_the_data(server, user_home, capsys):
    assert fetch(server) == 0
    dest = user_data_dir()
    assert dest == user_home / "h2df" / "data"
    assert_same_files(dest, server.root)
    assert leftovers(dest) == []
    out = capsys.readouterr().out
    assert out.count("downloaded, SHA-256 checked") == len(DATA_FILES)
    assert f"the data is in {dest}; h2df finds it there" in out
    assert default_data_dir() == dest

    requests = len(server.requests)
    assert fetch(server) == 0   # everything there and intact: nothing downloaded again
    assert len(server.requests) == requests
    assert capsys.readouterr().out.count("already there, SHA-256 checked") == len(DATA_FILES)


def test_fetch_to_another_folder_says_what_to_export(server, user_home, tmp_path, capsys):
    dest = tmp_path / "elsewhere"
    assert fetch(server, "--to", str(dest)) == 0
    assert_same_files(dest, server.root)
    assert f"to use it: export H2DF_DATA_DIR={dest}" in capsys.readouterr().out


@pytest.mark.parametrize("ranges", [True, False], ids=["resumed with a Range request", "server without Range"])
def test_a_cut_connection_leaves_nothing_at_the_final_path_and_the_next_fetch_completes_it(
        server, tmp_path, capsys, ranges):
    server.ranges = ranges
    server.cut_after[TEST_502] = CUT_AFTER
    dest = tmp_path / "data"
    assert fetch(server, "--to", str(dest)) == 2
    error = capsys.readouterr().err
    assert f"{TEST_502}: the connection to" in error and f"closed after {CUT_AFTER:,} of" in error
    assert "again to resume" in error
    assert not (dest / TEST_502).exists()
    assert (dest / f"{TEST_502}.part").stat().st_size == CUT_AFTER

    assert fetch(server, "--to", str(dest)) == 0
    assert server.requests[-len(DATA_FILES)] == (TEST_502, f"bytes={CUT_AFTER}-")
    assert_same_files(dest, server.root)
    assert leftovers(dest) == []


def test_a_file_that_does_not_match_its_checksum_is_named_and_deleted(server, tmp_path, capsys):
    corrupted = bytearray((server.root / MODEL).read_bytes())
    corrupted[1000] ^= 0xFF
    (server.root / MODEL).write_bytes(corrupted)
    dest = tmp_path / "data"
    assert fetch(server, "--to", str(dest)) == 2
    error = capsys.readouterr().err
    assert f"{MODEL}: the download from {server.url}/{MODEL} has SHA-256" in error and "deleted it" in error
    assert not (dest / MODEL).exists() and leftovers(dest) == []
    assert (dest / TEST_502).is_file()   # the file before it, verified, stays


def test_a_server_error_leaves_nothing_written(server, tmp_path, capsys):
    server.fail[TEST_502] = 503
    dest = tmp_path / "data"
    assert fetch(server, "--to", str(dest)) == 2
    error = capsys.readouterr().err
    assert f"{TEST_502}: {server.url}/{TEST_502} answered HTTP 503" in error and "--base-url" in error
    assert not (dest / TEST_502).exists() and leftovers(dest) == []


def test_an_unreachable_server_is_a_clear_error(server, tmp_path, capsys):
    url = server.url
    server.shutdown()
    server.server_close()   # nothing listens on the port any more
    assert cli.main(["data", "fetch", "--base-url", url, "--to", str(tmp_path / "data")]) == 2
    assert f"{TEST_502}: cannot reach {url}/{TEST_502}" in capsys.readouterr().err


def test_the_data_folder_is_resolved_in_the_documented_order(tmp_path, monkeypatch, user_home):
    def filled(folder: pathlib.Path) -> pathlib.Path:
        for file in DATA_FILES:
            (folder / file.path).parent.mkdir(parents=True, exist_ok=True)
            (folder / file.path).write_bytes(b"")
        return folder

    shared = tmp_path / "shared"
    monkeypatch.setattr(data_files, "shared_data_dir", lambda: shared)
    user = user_data_dir()
    assert default_data_dir() == user   # nothing anywhere: the folder the fetch fills
    filled(shared)
    assert default_data_dir() == shared
    filled(user)
    (user / MODEL).unlink()
    assert default_data_dir() == shared   # an incomplete user folder does not count
    filled(user)
    assert default_data_dir() == user
    monkeypatch.setenv(data_files.DATA_DIR_VARIABLE, str(tmp_path / "chosen"))
    assert default_data_dir() == tmp_path / "chosen"   # the variable wins, data or not


@pytest.mark.graph
@pytest.mark.timeout(300)
def test_the_demo_without_data_skips_the_data_steps_in_one_line_and_runs_the_rest(tmp_path):
    empty = tmp_path / "no-data"
    empty.mkdir()
    run = tmp_path / "demo"
    completed = subprocess.run([str(REPO / "scripts" / "demo.sh"), str(run)], capture_output=True, text=True,
                               env={**os.environ, "H2DF_DATA_DIR": str(empty), "DEMO_QUICK": "1"}, timeout=280)
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-3000:]
    first = completed.stdout.splitlines()[0]
    assert first.startswith(f"demo: no engine data in {empty}, so skipping steps 1-3") and "h2df data fetch" in first
    assert not (run / "test502_bag").exists()
    assert (run / "sysid_bag" / "metadata.yaml").is_file()
    for algo in ("ppo", "td3"):
        assert (run / f"validate_{algo}_gru.json").is_file()
    for graph in ("cascade", "fallback", "ppo", "td3"):
        assert (run / "graph" / graph / "metrics.json").is_file(), graph
    assert (run / "graph" / "cascade" / "report.png").is_file()
    assert f"demo finished: everything is in {run}" in completed.stdout
