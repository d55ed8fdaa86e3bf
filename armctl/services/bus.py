"""Zenoh plumbing shared by every armctl process: sessions, liveliness, queries, clean shutdown.

Why the shutdown dance: once zenoh 1.10 is open in a process, Ctrl-C no longer raises
KeyboardInterrupt, and a process exiting with a callback subscriber still declared hangs. So every
process waits on an event set by SIGINT/SIGTERM, then undeclares what it declared and closes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from contextlib import ExitStack
from typing import Any

import zenoh

from armctl.services import logs, security
from armctl.shared import codec
from armctl.shared.calibration import load_checked_config
from armctl.shared.config import ArmConfig
from armctl.shared.keys import ArmKeys

DEFAULT_QUERY_TIMEOUT_S = 2.0
REALTIME_PRIORITY = 10  # SCHED_FIFO priority of a timing-critical process, when the system grants it
GIL_SWITCH_INTERVAL_S = 0.0005  # a thread waits at most this long for another thread's GIL
ZENOH_CONFIG_ENV = "ARMCTL_ZENOH_CONFIG"


class RemoteError(Exception):
    """An error reply (or no reply) from a service: a code and words for people."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def zenoh_config(
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    extra: dict[str, Any] | None = None,
    base: str | os.PathLike[str] | None = None,
) -> zenoh.Config:
    """A zenoh config: explicit endpoints switch multicast scouting off (it only adds noise then).

    It starts from the zenoh config file `base`, else the one named by $ARMCTL_ZENOH_CONFIG, so a
    role's TLS identity or lease settings reach every armctl process alike (docs/security.md). A
    config that carries a TLS identity reaches and serves `tcp/` endpoints as `tls/` ones: a role
    never falls back to plain text."""
    path = base or os.environ.get(ZENOH_CONFIG_ENV)
    config = zenoh.Config.from_file(str(path)) if path else zenoh.Config()
    if security.has_tls_identity(config):
        connect, listen = security.tls_endpoints(connect), security.tls_endpoints(listen)
    config.insert_json5("mode", json.dumps(mode))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(not connect and mode != "router"))
    for key, value in (extra or {}).items():
        config.insert_json5(key, json.dumps(value))
    return config


def open_session(
    connect: Sequence[str] = (),
    mode: str = "client",
    listen: Sequence[str] = (),
    extra: dict[str, Any] | None = None,
    base: str | os.PathLike[str] | None = None,
) -> zenoh.Session:
    return zenoh.open(zenoh_config(mode, connect, listen, extra, base))


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """--config, --arm and --connect, the same for every process and client."""
    parser.add_argument("--config", metavar="FILE", help="arm file (TOML); the seed arm when omitted")
    parser.add_argument("--arm", metavar="ID", help="arm id (default: the arm file's arm_id)")
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; default: the arm file's)",
    )


def resolve(args: argparse.Namespace) -> tuple[ArmConfig, ArmKeys, list[str]]:
    """The arm config (checked as `armctl up` checks it), its keys and the endpoints to connect to,
    from the common arguments."""
    config = load_checked_config(args.config)
    arm = args.arm or config.arm_id
    connect = list(args.connect) if args.connect else list(config.zenoh.connect)
    return config, ArmKeys(arm), connect


def reply_ok(query: zenoh.Query, message: dict[str, Any]) -> None:
    query.reply(query.key_expr, codec.encode(message))


def reply_error(query: zenoh.Query, error: codec.MessageError | RemoteError) -> None:
    query.reply_err(codec.encode({"code": error.code, "message": logs.bounded(error.message)}))


def request_payload(query: zenoh.Query) -> dict[str, Any]:
    """The decoded request map of a query (empty when it carries no payload)."""
    return codec.decode(query.payload.to_bytes()) if query.payload is not None else {}


def serve(handler: Callable[[dict[str, Any]], dict[str, Any]], name: str, log: Callable[[str], None]):
    """A queryable callback around `handler(request) -> reply`: bad requests get an error reply
    and a log line (bounded, and rate-limited with a count); nothing a client sends can raise out
    of the callback."""
    limited = logs.RateLimitedLog(log)

    def callback(query: zenoh.Query) -> None:
        try:
            reply_ok(query, handler(request_payload(query)))
        except (codec.MessageError, RemoteError) as exc:
            limited(f"{name}: rejected request", f"{name}: rejected request: {exc}")
            reply_error(query, exc)
        except Exception as exc:  # a bug must not kill the service; the client still hears why
            limited(f"{name}: internal error", f"{name}: internal error: {type(exc).__name__}: {exc}")
            reply_error(query, RemoteError("internal", f"{type(exc).__name__}: {exc}"))

    return callback


def subscriber_callback(
    name: str, handle: Callable[[dict[str, Any]], None], log: Callable[[str], None], peer: PeerFilter | None = None
) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback around `handle(message)`: it drops what is not from `peer` (the owner
    of the key) or does not decode, with a bounded, rate-limited log line; nothing a publisher
    sends can raise out of the callback."""
    limited = logs.RateLimitedLog(log)

    def callback(sample: zenoh.Sample) -> None:
        if peer is not None and (why := peer.refusal(sample)):
            limited(f"{name}: ignored a sample", f"{name}: ignored a sample {why}")
            return
        try:
            handle(codec.decode(sample.payload.to_bytes()))
        except ValueError as exc:  # codec.MessageError, ConfigError: a bad message
            limited(f"{name}: ignored a bad message", f"{name}: ignored a bad message: {exc}")
        except Exception as exc:  # a bug must not silence the subscriber
            limited(f"{name}: internal error", f"{name}: internal error: {type(exc).__name__}: {exc}")

    return callback


def _replies(session: zenoh.Session, key: str, request: dict[str, Any] | None, timeout: float, target: Any):
    payload = codec.encode(request) if request is not None else None
    # No consolidation: several queryables answer on the same key (e-stop), and AUTO keeps only one.
    return session.get(key, payload=payload, timeout=timeout, target=target, consolidation=zenoh.ConsolidationMode.NONE)


def _decode_reply(reply: zenoh.Reply) -> dict[str, Any]:
    if reply.ok is not None:
        return codec.decode(reply.ok.payload.to_bytes())
    try:
        error = codec.decode(reply.err.payload.to_bytes())
        raise RemoteError(str(error.get("code", "error")), str(error.get("message", "")))
    except codec.MessageError as exc:
        raise RemoteError("error", reply.err.payload.to_string()) from exc


def call(
    session: zenoh.Session, key: str, request: dict[str, Any] | None = None, timeout: float = DEFAULT_QUERY_TIMEOUT_S
) -> dict[str, Any]:
    """One request to one service: its reply map, or RemoteError (its error reply, or no reply)."""
    for reply in _replies(session, key, request, timeout, zenoh.QueryTarget.BEST_MATCHING):
        return _decode_reply(reply)
    raise RemoteError("no_reply", f"no service answered on {key} within {timeout:g} s")


def call_all(
    session: zenoh.Session, key: str, request: dict[str, Any] | None = None, timeout: float = DEFAULT_QUERY_TIMEOUT_S
) -> list[dict[str, Any] | RemoteError]:
    """A request to every queryable on the key (e-stop reaches trajectory and gateway alike)."""
    results: list[dict[str, Any] | RemoteError] = []
    for reply in _replies(session, key, request, timeout, zenoh.QueryTarget.ALL):
        try:
            results.append(_decode_reply(reply))
        except RemoteError as exc:
            results.append(exc)
    return results


def alive_services(session: zenoh.Session, keys: ArmKeys, timeout: float = 1.0) -> set[str]:
    """Which services of the arm have their liveliness token up now."""
    found = set()
    for reply in session.liveliness().get(keys.alive_any, timeout=timeout):
        if reply.ok is not None:
            found.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return found


def realtime(log: Callable[[str], None]) -> None:
    """Ask for real-time (FIFO) scheduling of this process before any thread starts (zenoh's and
    ours inherit it), and a short GIL switch interval: on a busy machine it keeps the trajectory's
    stream and the gateway's frames within a millisecond or two of their time, far inside the lead.
    Without the privilege the service still runs."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
        log(f"real-time priority {REALTIME_PRIORITY}")
    except (AttributeError, OSError) as exc:
        log(f"normal priority (no real-time scheduling: {exc})")
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)


def declare_alive(session: zenoh.Session, keys: ArmKeys, service: str) -> list[zenoh.LivelinessToken]:
    """A service's liveliness tokens: `alive/<service>` (what `armctl status` lists) and the one that
    names its zenoh session (what its peers' PeerFilter goes by)."""
    tokens = session.liveliness()
    return [tokens.declare_token(keys.alive(service)), tokens.declare_token(keys.holder(service, str(session.zid())))]


class SourcedPublisher:
    """A publisher whose samples carry its id as zenoh's source info, so that a subscriber can tell
    which session sent them (PeerFilter)."""

    def __init__(self, session: zenoh.Session, key: str, **options: Any) -> None:
        self._publisher = session.declare_publisher(key, **options)
        self._sequence = itertools.count()

    def put(self, payload: bytes) -> None:
        self._publisher.put(payload, source_info=zenoh.SourceInfo(self._publisher.id, next(self._sequence)))

    def undeclare(self) -> None:
        self._publisher.undeclare()


class PeerFilter:
    """Which zenoh session runs a peer service (by its `alive/<service>/<zid>` token), so that a
    service takes what it hears on the peer's keys from that session only.

    Defence in depth for stacks without access control (docs/security.md): a second gateway started
    for the same arm, or a tool publishing on a live stack, is ignored instead of mixed in. It
    does not stop a deliberate attacker, who can stamp the peer's id on its own samples (source
    info is not authenticated): that is what `--secure` is for. While no session holds the token
    (a peer run by hand, or a test's stand-in), there is nobody to tell apart and every sample is taken."""

    def __init__(self, session: zenoh.Session, keys: ArmKeys, service: str) -> None:
        self.service = service
        self._holders: set[str] = set()
        self._lock = threading.Lock()
        self.subscriber = session.liveliness().declare_subscriber(keys.holders(service), self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        zid = str(sample.key_expr).rsplit("/", 1)[1]
        with self._lock:
            (self._holders.add if sample.kind == zenoh.SampleKind.PUT else self._holders.discard)(zid)

    def refusal(self, sample: zenoh.Sample) -> str | None:
        """Why `sample` is not to be taken from its sender; None when it is."""
        with self._lock:
            holders = sorted(self._holders)
        if not holders:
            return None
        info = sample.source_info
        source = str(info.source_id.zid) if info is not None else None
        if len(holders) > 1:
            return f"{len(holders)} sessions claim to run the {self.service} ({', '.join(holders)}): taking from none"
        if source != holders[0]:
            sender = source or "unknown"
            return f"not from the {self.service} (sent by session {sender}; the {self.service} is {holders[0]})"
        return None


def close_all(session: zenoh.Session, declared: Iterable[Any]) -> None:
    """Undeclare subscribers, queryables and tokens, then close: the only exit that never hangs."""
    with ExitStack() as stack:
        stack.callback(session.close)
        for entity in declared:
            stack.callback(entity.undeclare)
