"""training.cluster: the address of a Ray cluster is checked before ray.init (which retries an
address nobody answers at, or one that is not Ray's, for minutes, deaf to Ctrl-C)."""

import http.server
import socket
import socketserver
import threading
import time

import pytest

from training import cluster


def _serve(handler_cls):
    srv = socketserver.TCPServer(("127.0.0.1", 0), handler_cls)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


class _Settings(socketserver.BaseRequestHandler):
    """What a gRPC server (Ray's GCS) does first: an HTTP/2 SETTINGS frame."""

    def handle(self):
        self.request.recv(64)
        self.request.sendall(bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))


class _Silent(socketserver.BaseRequestHandler):
    def handle(self):
        time.sleep(0.5)


@pytest.mark.parametrize("handler", [_Quiet, _Silent])
def test_a_port_that_answers_but_is_not_ray_is_refused_at_once(handler, monkeypatch):
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 0.3)
    srv = _serve(handler)
    try:
        start = time.perf_counter()
        with pytest.raises(ValueError, match="something answers there, but not a Ray cluster"):
            cluster.ray_address(f"127.0.0.1:{srv.server_address[1]}")
        assert time.perf_counter() - start < 5
    finally:
        srv.shutdown()
        srv.server_close()


def test_a_server_speaking_http2_passes_the_probe():
    srv = _serve(_Settings)
    try:
        address = f"127.0.0.1:{srv.server_address[1]}"
        assert cluster.ray_address(address) == address
    finally:
        srv.shutdown()
        srv.server_close()


def test_nobody_listening_and_malformed_addresses_are_refused(monkeypatch):
    with socket.socket() as s:  # a port nothing listens at
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ValueError, match="no Ray cluster answers there"):
        cluster.ray_address(f"127.0.0.1:{port}")
    for bad in ("", "host", "host:0", "host:99999", "host:port"):
        with pytest.raises(ValueError, match="must be 'auto', 'host:port'"):
            cluster.ray_address(bad)
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    assert cluster.ray_address(None) == "auto"
    monkeypatch.delenv("RAY_ADDRESS")
    assert cluster.ray_address(None) is None


def test_train_rllib_and_the_study_refuse_a_port_that_is_not_ray(tmp_path, capsys, monkeypatch):
    from training import study, train_rllib

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 0.3)
    srv = _serve(_Quiet)
    address = f"127.0.0.1:{srv.server_address[1]}"
    try:
        with pytest.raises(SystemExit) as exc:
            train_rllib.cli(["--address", address, "--out", str(tmp_path / "r")])
        assert exc.value.code == 2
        with pytest.raises(SystemExit) as exc:
            study.main(["--backend", "ray", "--address", address, "--out", str(tmp_path / "s")])
        assert exc.value.code == 2
    finally:
        srv.shutdown()
        srv.server_close()
    err = capsys.readouterr().err
    assert err.count("not a Ray cluster's GCS") == 2
    assert not (tmp_path / "r").exists() and not (tmp_path / "s").exists()
