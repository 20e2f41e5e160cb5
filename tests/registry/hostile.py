"""Hostile web servers on loopback, as an attacker would run them for an http-01 "proof":
one that trickles a byte at a time, one with an endless body, one that redirects, and a
bystander that records whether anything reached it."""

from __future__ import annotations

import socket
import threading
import time


class RawServer:
    """A TCP server whose every connection is handled by ``handle(conn)`` in its own thread."""

    def __init__(self, handle) -> None:
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(128)
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.connections = 0
        self._stop = threading.Event()
        self._handle = handle
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.connections += 1
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(30)
            conn.recv(4096)  # the request line and headers
            self._handle(conn, self._stop)
        except OSError:
            pass
        finally:
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self.sock.close()


def trickle(every_s: float = 1.0):
    """Headers at once, then one body byte every ``every_s`` seconds, for ever."""

    def handle(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: 1000000\r\n\r\n")
        while not stop.wait(every_s):
            conn.sendall(b"x")

    return handle


def endless(conn: socket.socket, stop: threading.Event) -> None:
    """A chunked body that never ends, as fast as the socket takes it."""
    conn.sendall(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n")
    chunk = b"4000\r\n" + b"x" * 0x4000 + b"\r\n"
    t0 = time.time()
    while not stop.is_set() and time.time() - t0 < 30:
        conn.sendall(chunk)


def redirect_to(url: str):
    def handle(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(f"HTTP/1.1 302 Found\r\nLocation: {url}\r\nContent-Length: 0\r\n\r\n".encode())

    return handle


def answer(body: bytes):
    def handle(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: %d\r\n\r\n%s" % (len(body), body))

    return handle
