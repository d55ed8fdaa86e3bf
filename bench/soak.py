"""Soak: the whole stack streaming at 100 Hz under random goals and preemptions for N minutes.

    .venv/bin/python bench/soak.py [--minutes 10] [--device sim|avr] [--json bench/results/soak.json]

Router, kinematics, trajectory (at 100 Hz), gateway and the device (the simulated one, or the
firmware in simavr) run as separate processes on loopback. A client sends random joint goals at
random intervals (some finish, most are preempted mid-move). Each setpoint is followed from its
publisher to the firmware: the trajectory numbers it (`seq`, stamped at the publisher), the gateway
writes it and maps the firmware's acknowledgement (its STATE's `last_seq`) back to that number on
joints/state (`command_seq`, `firmware_seq`). So, over the run:

- sent          setpoints the trajectory numbered (last seq - first seq + 1)
- received      setpoints the soak's own subscriber got (a second receiver of the same stream)
- gateway       setpoints the gateway took: targets written (frames_sent) + refused (rejected_commands)
- acknowledged  setpoints the firmware applied and reported (distinct command_seq on joints/state)
- lost          sent but never acknowledged; reordered: acknowledged after a later one;
                duplicated: one setpoint acknowledged under two firmware sequence numbers
- latency       publisher stamp -> the gateway's receipt of the firmware's STATE for it (median, p99)
- RSS           of every process after warm-up and at the end (growth above 5 MiB fails the run)

Figures are printed and, with --json, written for `python -m bench.reliability_report`. The exit
status is 1 when anything was lost, reordered or duplicated, or a process grew.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import math
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from services import bus
from services.avrsim import FIRMWARE_ELF, AvrSimUnavailable, check_available
from services.serial_mitm import TO_DEVICE, TO_HOST, Mitm, Seen
from shared import codec, wire
from shared.keys import ArmKeys
from shared.messages.joints import DeviceStatus, JointCommand, JointState
from shared.messages.trajectory import GoalRequest

ROOT = Path(__file__).resolve().parent.parent
KEYS = ArmKeys("arm0")
HOME_DEG = np.array([90.0, 90.0, -90.0, 0.0])
RATE_HZ = 100
WARMUP_S = 5.0
TAIL_S = 1.0  # setpoints of the last second are not judged: their acknowledgement may be in flight
RSS_GROWTH_LIMIT_KIB = 5 * 1024  # "no growth beyond a few MB" over the run


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


class Procs:
    """The stack's processes, each logging to a file; stopped by PID (SIGTERM, then SIGKILL)."""

    def __init__(self, logdir: Path) -> None:
        self.logdir = logdir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *argv: str) -> subprocess.Popen:
        log = (self.logdir / f"{name}.log").open("w")
        proc = subprocess.Popen(
            [sys.executable, *argv],
            cwd=ROOT,
            stdout=subprocess.PIPE if name == "device" else log,
            stderr=log,
            text=True,
        )
        self.procs[name] = proc
        return proc

    def stop(self) -> None:
        for proc in reversed(self.procs.values()):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in reversed(self.procs.values()):
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


class Watch:
    """What the soak sees of the stack: every setpoint, every joint state, the latest device status,
    and on the serial line (a pass-through Mitm) every target written and every STATE's last_seq."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.written: list[tuple[int, float]] = []  # wire seq of each SET_TARGETS, time on the line
        self.applied: set[int] = set()  # last_seq of every STATE: the targets the firmware applied
        self.commands: list[tuple[int, float, float]] = []  # seq, publisher stamp, arrival
        self.states: list[tuple[int | None, int, float]] = []  # command_seq, firmware_seq, gateway stamp
        self.status: DeviceStatus | None = None
        self.declared = [
            session.declare_subscriber(KEYS.joints_command, self._on_command),
            session.declare_subscriber(KEYS.joints_state, self._on_state),
            session.declare_subscriber(KEYS.device_status, self._on_status),
        ]

    def on_line(self, direction: str, seen: Seen) -> None:
        msg = seen.frame.msg
        if direction == TO_DEVICE and isinstance(msg, wire.SetTargets):
            self.written.append((seen.frame.seq, seen.t))
        elif direction == TO_HOST and isinstance(msg, wire.State):
            self.applied.add(msg.last_seq)

    def _on_command(self, sample) -> None:
        cmd = JointCommand.from_message(codec.decode(sample.payload.to_bytes()))
        with self.lock:
            self.commands.append((cmd.seq, cmd.stamp, time.time()))

    def _on_state(self, sample) -> None:
        state = JointState.from_message(codec.decode(sample.payload.to_bytes()))
        with self.lock:
            self.states.append((state.command_seq, state.firmware_seq, state.stamp))

    def _on_status(self, sample) -> None:
        status = DeviceStatus.from_message(codec.decode(sample.payload.to_bytes()))
        with self.lock:
            self.status = status

    def close(self) -> None:
        for entity in self.declared:
            entity.undeclare()


def drain(proc: subprocess.Popen) -> None:
    """Read the device's stdout to its end, so its pipe never fills."""
    for _ in proc.stdout:
        pass


def wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit(f"soak: timed out waiting for {what}")
        time.sleep(0.05)


def goals(session, stop: threading.Event, rng: random.Random, outcome: dict[str, int]) -> None:
    """Random joint goals within ±40° of home at random intervals: some finish, most are preempted."""
    while not stop.is_set():
        target = np.radians(HOME_DEG + np.array([rng.uniform(-40.0, 40.0) for _ in HOME_DEG]))
        duration = rng.choice([None, rng.uniform(0.3, 1.5)])
        try:
            bus.call(
                session, KEYS.trajectory_goal, GoalRequest("joints", positions=target, duration=duration).to_message()
            )
            outcome["accepted"] += 1
        except bus.RemoteError as exc:
            outcome[f"refused {exc.code}"] = outcome.get(f"refused {exc.code}", 0) + 1
        stop.wait(rng.uniform(0.2, 1.5))


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.array(values), q)) if values else math.nan


def analyse(watch: Watch, refused: int, t_start: float, t_end: float) -> dict[str, Any]:
    """The stream's figures over the setpoints stamped in [t_start, t_end - TAIL_S]."""
    with watch.lock:
        commands = [c for c in watch.commands if t_start <= c[1] <= t_end]
        unmapped = sum(1 for s in watch.states if t_start <= s[2] <= t_end and s[0] is None)
        states = [s for s in watch.states if s[2] >= t_start and s[0] is not None]
        written = [w for w, t in watch.written if t_start <= t <= t_end - TAIL_S]
        applied = set(watch.applied)
    seqs = [c[0] for c in commands]
    judged = [c[0] for c in commands if c[1] <= t_end - TAIL_S]
    if not judged:
        raise SystemExit("soak: no setpoint in the judged window")
    stamp = {c[0]: c[1] for c in commands}
    acked_by: dict[int, set[int]] = {}
    first_ack: dict[int, float] = {}
    order: list[int] = []
    for command_seq, firmware_seq, at in states:
        if firmware_seq not in acked_by.setdefault(command_seq, set()):
            acked_by[command_seq].add(firmware_seq)
            order.append(command_seq)
        first_ack.setdefault(command_seq, at)
    window = set(range(min(judged), max(judged) + 1))
    acked = window & set(acked_by)
    latency = [(first_ack[s] - stamp[s]) * 1000 for s in acked if s in stamp]
    return {
        "sent": len(window),
        "received_by_soak": len(window & set(seqs)),
        "written_by_gateway": len(written),
        "refused_by_gateway": refused,
        "written_not_applied": len(set(written) - applied),
        "states_without_command_seq": unmapped,
        "acknowledged": len(acked),
        "lost": len(window - acked),
        "lost_seqs": sorted(window - acked)[:20],
        # ms from a lost setpoint's stamp to the next one's: a short gap means the gateway took the next
        # before writing it (it writes only the latest setpoint)
        "lost_next_gap_ms": [
            round((stamp[s + 1] - stamp[s]) * 1000, 2)
            for s in sorted(window - acked)[:20]
            if s in stamp and s + 1 in stamp
        ],
        "reordered": sum(1 for a, b in itertools.pairwise(order) if b < a),
        "duplicated": sum(1 for s in acked if len(acked_by[s]) > 1) + (len(seqs) - len(set(seqs))),
        "latency_median_ms": round(percentile(latency, 50), 2),
        "latency_p99_ms": round(percentile(latency, 99), 2),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--device", choices=("sim", "avr"), default="sim")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", type=Path, help="also write the figures here (for bench/reliability_report.py)")
    args = parser.parse_args(argv)
    if args.device == "avr":
        try:
            check_available(FIRMWARE_ELF)
        except AvrSimUnavailable as exc:
            raise SystemExit(f"soak: {exc}") from None

    logdir = Path(tempfile.mkdtemp(prefix="armctl-soak-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Procs(logdir)
    session = None
    watch = None
    mitm = None
    try:
        procs.start("router", "-m", "services.router", "--listen", endpoint)
        if args.device == "sim":
            procs.start("device", "-m", "services.simdevice")
        else:
            procs.start("device", "-m", "services.avrsim", "--elf", str(FIRMWARE_ELF))
        line = procs.procs["device"].stdout.readline()
        if not line.startswith("PTY "):
            raise SystemExit(f"soak: the device did not start: {line!r}")
        threading.Thread(target=drain, args=(procs.procs["device"],), daemon=True).start()
        time.sleep(0.5)
        session = bus.open_session([endpoint])
        watch = Watch(session)
        mitm = Mitm(line.split()[1], logdir / "port", observe=watch.on_line, keep=False).start()
        procs.start("gateway", "-m", "services.gateway", "--connect", endpoint, "--port", str(mitm.link))
        procs.start("kinematics", "-m", "services.kinematics", "--connect", endpoint)
        wait(lambda: watch.status is not None and watch.status.link == "up", 30, "the link")
        procs.start("trajectory", "-m", "services.trajectory", "--connect", endpoint, "--rate", str(RATE_HZ))
        wait(lambda: len(watch.commands) > 50 and watch.states, 30, "the setpoint stream and the arm's state")
        time.sleep(WARMUP_S)
        rss0 = {name: rss_kib(p.pid) for name, p in procs.procs.items()}
        samples = [rss0]  # every 30 s: growth that goes on is a leak, a step at the start is not
        counters0 = dict(watch.status.counters)
        t_start = time.time()
        stop = threading.Event()
        outcome = {"accepted": 0}
        thread = threading.Thread(target=goals, args=(session, stop, random.Random(args.seed), outcome), daemon=True)
        thread.start()
        print(f"soak: {args.minutes:g} min at {RATE_HZ} Hz on the {args.device} device; logs in {logdir}", flush=True)
        end = t_start + args.minutes * 60
        while time.time() < end:
            time.sleep(min(30.0, max(0.0, end - time.time())))
            dead = [name for name, p in procs.procs.items() if p.poll() is not None]
            if dead:
                raise SystemExit(f"soak: {', '.join(dead)} exited; logs in {logdir}")
            samples.append({name: rss_kib(p.pid) for name, p in procs.procs.items()})
            print(f"soak: {int(time.time() - t_start)} s, {len(watch.commands)} setpoints seen", flush=True)
        stop.set()
        thread.join()
        t_end = time.time()
        time.sleep(TAIL_S + 1.5)  # the last acknowledgements, and a device status after them
        counters1 = dict(watch.status.counters)
        rss1 = {name: rss_kib(p.pid) for name, p in procs.procs.items()}
        figures = analyse(watch, counters1["rejected_commands"] - counters0["rejected_commands"], t_start, t_end)
        figures["link_errors"] = {
            k: counters1[k] - counters0[k]
            for k in ("crc_errors", "framing_errors", "overruns", "rx_crc_errors", "rx_framing_errors")
        }
    finally:
        if watch is not None:
            watch.close()
        if session is not None:
            session.close()
        procs.stop()
        if mitm is not None:
            mitm.stop()
    figures |= {
        "minutes": args.minutes,
        "device": args.device,
        "rate_hz": RATE_HZ,
        "goals": outcome,
        "rss_kib": {name: {"start": rss0[name], "end": rss1[name]} for name in rss0},
        "rss_samples_kib": {name: [sample[name] for sample in samples] for name in rss0},
        "date": datetime.date.today().isoformat(),
    }
    print(json.dumps(figures, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    clean = figures["lost"] == figures["reordered"] == figures["duplicated"] == 0
    grown = [name for name, rss in figures["rss_kib"].items() if rss["end"] - rss["start"] > RSS_GROWTH_LIMIT_KIB]
    if grown:
        print(f"soak: RSS grew by more than {RSS_GROWTH_LIMIT_KIB // 1024} MiB: {', '.join(grown)}")
    return 0 if clean and not grown else 1


if __name__ == "__main__":
    sys.exit(main())
