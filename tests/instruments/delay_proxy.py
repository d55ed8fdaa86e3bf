"""A TCP proxy that delays every message by a random time: a slow, jittery network for tests and benches.

`DelayProxy(target_port, mean_s, spread_s)` listens on a free loopback port; each connection is
forwarded to 127.0.0.1:target_port both ways, every chunk read (a zenoh batch, usually one message)
delivered mean_s ± spread_s (uniform) after it arrived, in order (a chunk never overtakes the one
before it, as on a TCP path). There is no tc netem on these machines; this stands in for Wi-Fi.
"""

from __future__ import annotations

import contextlib
import heapq
import random
import socket
import threading
import time
from types import TracebackType

CHUNK = 65536


class _Pipe:
    """One direction of one connection: a reader that stamps chunks, a writer that releases them."""

    def __init__(self, src: socket.socket, dst: socket.socket, proxy: DelayProxy) -> None:
        self.src, self.dst, self.proxy = src, dst, proxy
        self.queue: list[tuple[float, int, bytes]] = []
        self.cond = threading.Condition()
        self.count = 0
        self.last_due = 0.0
        self.closed = False
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._write, daemon=True).start()

    def _read(self) -> None:
        try:
            while data := self.src.recv(CHUNK):
                with self.cond:
                    due = max(self.last_due, time.monotonic() + self.proxy.delay())
                    self.last_due = due
                    self.count += 1
                    heapq.heappush(self.queue, (due, self.count, data))
                    self.cond.notify()
        except OSError:
            pass
        with self.cond:
            self.closed = True
            self.cond.notify()

    def _write(self) -> None:
        try:
            while True:
                with self.cond:
                    while not self.queue and not self.closed:
                        self.cond.wait()
                    if not self.queue:
                        break
                    due, _, data = self.queue[0]
                    wait = due - time.monotonic()
                    if wait > 0:
                        self.cond.wait(wait)
                        continue
                    heapq.heappop(self.queue)
                self.dst.sendall(data)
        except OSError:
            pass
        for sock in (self.dst, self.src):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)


class DelayProxy:
    """Listens on 127.0.0.1:`port`, forwards to 127.0.0.1:`target_port` with each chunk delayed."""

    def __init__(self, target_port: int, mean_s: float, spread_s: float, seed: int = 0) -> None:
        self.target_port = target_port
        self.mean_s, self.spread_s = mean_s, spread_s
        self._random = random.Random(seed)
        self._lock = threading.Lock()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._sockets: list[socket.socket] = []
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def delay(self) -> float:
        with self._lock:
            return max(0.0, self.mean_s + self._random.uniform(-self.spread_s, self.spread_s))

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:
                client.close()
                continue
            for sock in (client, upstream):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._sockets.append(sock)
            _Pipe(client, upstream, self)
            _Pipe(upstream, client, self)

    def close(self) -> None:
        self._stop.set()
        self._server.close()
        for sock in self._sockets:
            with contextlib.suppress(OSError):
                sock.close()

    def __enter__(self) -> DelayProxy:
        return self

    def __exit__(self, *exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        self.close()
