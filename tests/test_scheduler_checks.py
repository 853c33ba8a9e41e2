"""``--scheduler`` addresses that are not Dask schedulers are refused in one line, before any work:
an HTTP server, a server that sends bytes, a silent one (bounded by ``--connect-timeout``),
``tls://`` and the empty string. Local sockets on 127.0.0.1 only."""
from __future__ import annotations

import http.server
import socket
import threading
from pathlib import Path

import pytest

from fwuav_drake.cli import main
from fwuav_drake.executors import check_scheduler, check_scheduler_address, open_executor

pytest.importorskip("distributed")


def _serve(handler) -> tuple[str, socket.socket]:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    kept: list[socket.socket] = []

    def loop() -> None:
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            kept.append(conn)
            threading.Thread(target=handler, args=(conn,), daemon=True).start()

    threading.Thread(target=loop, daemon=True).start()
    return f"tcp://127.0.0.1:{srv.getsockname()[1]}", srv


@pytest.fixture
def garbage_server():
    def send_bytes(conn: socket.socket) -> None:
        conn.sendall(b"\xff" * 64 + b"HTTP/1.0 200 OK\r\n\r\n")

    address, srv = _serve(send_bytes)
    yield address
    srv.close()


@pytest.fixture
def silent_server():
    address, srv = _serve(lambda conn: None)  # accepts and never answers
    yield address
    srv.close()


@pytest.fixture
def http_server():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"tcp://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_a_server_that_sends_bytes_is_not_a_scheduler(garbage_server) -> None:
    with pytest.raises(RuntimeError, match="did not answer as a Dask scheduler") as err:
        check_scheduler(garbage_server, timeout=10)
    assert "\n" not in str(err.value) and garbage_server in str(err.value)


def test_a_silent_server_is_refused_after_the_connect_timeout(silent_server) -> None:
    with pytest.raises(RuntimeError, match=r"no Dask scheduler answered at .* within 1.5 s \(--connect-timeout"):
        check_scheduler(silent_server, timeout=1.5)
    with pytest.raises(RuntimeError, match="within 1.5 s"):  # open_executor shakes hands the same way
        with open_executor(workers=1, scheduler=silent_server, connect_timeout=1.5):
            pass


def test_an_http_server_is_refused_in_one_line(http_server) -> None:
    with pytest.raises(RuntimeError) as err:
        check_scheduler(http_server, timeout=3)
    msg = str(err.value)
    assert "\n" not in msg and http_server in msg
    assert "did not answer as a Dask scheduler" in msg or "within 3 s" in msg


@pytest.mark.parametrize("address,words", [
    ("", "is empty"), ("   ", "is empty"), ("tls://127.0.0.1:8786", "needs TLS certificates"),
    ("127.0.0.1:8786", "has no scheme"), ("inproc://x", "not tcp://HOST:PORT"), ("tcp://127.0.0.1", "HOST:PORT"),
    ("tcp://127.0.0.1:0", "port in 1 .. 65535"), ("tcp://127.0.0.1:99999", "port in"), ("tcp://:8786", "HOST:PORT"),
    ("tcp://host:87a6", "HOST:PORT"),
])
def test_malformed_addresses_are_refused_by_name(address, words) -> None:
    with pytest.raises(ValueError, match=words):
        check_scheduler_address(address)
    with pytest.raises(ValueError, match=words):  # the API: '' is not "work locally"
        with open_executor(workers=1, scheduler=address):
            pass


@pytest.mark.parametrize("address,words", [("", "is empty"), ("tls://127.0.0.1:8786", "needs TLS certificates")])
def test_the_cli_refuses_them_before_any_work(address, words, tmp_path: Path, capsys) -> None:
    work = tmp_path / "w"
    rc = main(["pipeline", "--tiny", "--workdir", str(work), "--no-progress", f"--scheduler={address}"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and words in err and "--scheduler" in err
    assert not work.exists()


def test_the_cli_refuses_a_byte_server_and_a_silent_one_before_any_work(garbage_server, silent_server,
                                                                        tmp_path: Path, capsys) -> None:
    for address, words in ((garbage_server, "did not answer as a Dask scheduler"), (silent_server, "within 1 s")):
        work = tmp_path / "w"
        rc = main(["pipeline", "--tiny", "--workdir", str(work), "--no-progress", "--scheduler", address,
                   "--connect-timeout", "1"])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and words in err, err
        assert not work.exists()
    for bad in ("0", "-1", "nan", "1e9"):
        assert main(["pipeline", "--tiny", "--workdir", str(tmp_path / "w"), "--connect-timeout", bad]) == 2
        assert "--connect-timeout" in capsys.readouterr().err
