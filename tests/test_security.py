"""The documented secure set-up (docs/security.md): user/password authentication plus access
control on the router. Only the trusted roles may command the arm; anyone with an account reads.

Real processes on loopback: `armctl router --auth --acl`, the simulated device, the gateway and
(second half) the trajectory service, all logged in as the services' role; the test's own client
sessions log in as `viewer` (unauthorised to command) and `operator` (authorised).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services import bus, launcher
from shared.arm import ArmModel
from shared.keys import ArmKeys
from shared.messages.trajectory import GoalRequest
from tests.conftest import Processes, free_port, wait_for_port, wait_until
from tests.stackutil import (
    HOME_DEG,
    Latest,
    Lines,
    armctl,
    drain,
    first_state,
    reaches,
    read_until,
    start_argv,
    stream_joint_command,
)

KEYS = ArmKeys("arm0")
TARGET_DEG = (110.0, 75.0, -70.0, 15.0)  # inside every limit, far from home (90, 90, -90, 0)


def login(endpoint: str, creds: Path) -> zenoh.Session:
    return bus.open_session([endpoint], extra={"transport/auth/usrpwd": launcher.credentials(creds)})


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`armctl secure init DIR`, as the README says."""
    directory = tmp_path_factory.mktemp("secure") / "armctl-secure"
    done = armctl("secure", "init", str(directory))
    assert done.returncode == 0, done.stderr
    assert {p.name for p in directory.iterdir()} == {
        "users.txt",
        "acl.json5",
        "service.json5",
        "operator.json5",
        "viewer.json5",
    }
    assert (directory / "users.txt").stat().st_mode & 0o077 == 0
    return directory


@pytest.fixture(scope="module")
def stack(secure: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Processes]]:
    """A secure router, the simulated device and a gateway (no trajectory service yet)."""
    procs = Processes()
    try:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        auth = ("--auth", str(secure / "users.txt"), "--acl", str(secure / "acl.json5"))
        drain(start_argv(procs, launcher.armctl_argv("router", "--listen", endpoint, *auth)))
        wait_for_port(port)
        tty = tmp_path_factory.mktemp("dev") / "tty"
        read_until(procs.start("services.simdevice", "--link", str(tty)), "PTY ")
        service_env = {bus.ZENOH_CONFIG_ENV: str(secure / "service.json5")}
        gateway = launcher.armctl_argv("service", "gateway", "--connect", endpoint, "--port", str(tty))
        drain(start_argv(procs, gateway, env=service_env))
        yield endpoint, procs
    finally:
        procs.stop_all()


@pytest.fixture(scope="module")
def viewer(stack: tuple[str, Processes], secure: Path) -> Iterator[zenoh.Session]:
    session = login(stack[0], secure / "viewer.json5")
    yield session
    session.close()


@pytest.fixture(scope="module")
def operator(stack: tuple[str, Processes], secure: Path) -> Iterator[zenoh.Session]:
    session = login(stack[0], secure / "operator.json5")
    yield session
    session.close()


@pytest.fixture(scope="module")
def device(viewer: zenoh.Session) -> Iterator[Latest]:
    """The gateway's device/status, as a viewer reads it (reading is open to every account)."""
    latest = Latest(viewer, KEYS.device_status)
    assert wait_until(lambda: latest.get() is not None and latest.get()["link"] == "up", 15), latest.get()
    yield latest
    latest.close()


def test_router_refuses_clients_without_a_valid_login(stack: tuple[str, Processes], secure: Path) -> None:
    with pytest.raises(zenoh.ZError):
        bus.open_session([stack[0]])
    wrong = secure / "wrong.json5"
    wrong.write_text('{transport: {auth: {usrpwd: {user: "operator", password: "not-the-password"}}}}')
    try:
        with pytest.raises(zenoh.ZError):
            login(stack[0], wrong)
    finally:
        wrong.unlink()


def test_a_viewer_reads_state_and_status(stack: tuple[str, Processes], secure: Path, device: Latest) -> None:
    assert device.get()["port"]
    done = armctl("status", "--json", "--connect", stack[0], env={bus.ZENOH_CONFIG_ENV: str(secure / "viewer.json5")})
    assert done.returncode == 0, done.stderr
    (arm,) = json.loads(done.stdout)["arms"]
    assert arm["arm"] == "arm0" and "gateway" in arm["services"] and arm["device"]["link"] == "up"


def test_a_viewers_joint_commands_never_reach_the_gateway(
    viewer: zenoh.Session, operator: zenoh.Session, device: Latest
) -> None:
    state = Latest(viewer, KEYS.joints_state)
    try:
        before = dict(device.get()["counters"])
        stream_joint_command(viewer, KEYS.joints_command, TARGET_DEG)
        time.sleep(1.2)  # a device/status period: any refused or written command would show
        after = device.get()
        assert not after["armed"], "a viewer's setpoint armed the servos"
        assert after["counters"]["rejected_commands"] == before["rejected_commands"]
        assert after["counters"]["frames_sent"] == before["frames_sent"], "the gateway wrote a viewer's target"
        assert state.count == 0, "the device moved (joints/state is published once armed)"

        stream_joint_command(operator, KEYS.joints_command, TARGET_DEG, n=60)
        assert wait_until(lambda: device.get()["armed"], 5), device.get()
        assert wait_until(
            lambda: state.get() is not None and np.allclose(np.degrees(state.get()["positions"]), TARGET_DEG, atol=1.0),
            5,
        ), state.get()
    finally:
        state.close()


def test_a_viewers_puts_on_command_keys_reach_nobody(stack: tuple[str, Processes], secure: Path) -> None:
    """Not even a fake DH announcement or a put on the e-stop key gets past the router."""
    guarded = (KEYS.joints_command, KEYS.trajectory_goal, KEYS.trajectory_cancel, KEYS.config_dh, KEYS.estop)
    service = login(stack[0], secure / "service.json5")
    viewer = login(stack[0], secure / "viewer.json5")
    operator = login(stack[0], secure / "operator.json5")
    heard: list[tuple[str, bytes]] = []
    subscribers = [
        service.declare_subscriber(key, lambda s: heard.append((str(s.key_expr), s.payload.to_bytes())))
        for key in guarded
    ]
    try:
        time.sleep(0.3)
        for key in guarded:
            viewer.put(key, b"from the viewer")
        operator.put(KEYS.config_dh, b"from the operator")  # undecodable: every reader ignores it
        assert wait_until(lambda: (KEYS.config_dh, b"from the operator") in heard, 3), heard
        time.sleep(0.3)
        assert [h for h in heard if h[1] == b"from the viewer"] == []
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()
        for session in (service, viewer, operator):
            session.close()


@pytest.fixture(scope="module")
def trajectory(stack: tuple[str, Processes], secure: Path, viewer: zenoh.Session) -> None:
    endpoint, procs = stack
    service_env = {bus.ZENOH_CONFIG_ENV: str(secure / "service.json5")}
    drain(start_argv(procs, launcher.armctl_argv("service", "trajectory", "--connect", endpoint), env=service_env))
    assert wait_until(lambda: "trajectory" in bus.alive_services(viewer, KEYS), 15)


def goal(deg: tuple[float, ...]) -> dict:
    return GoalRequest("joints", positions=np.radians(deg), duration=0.5).to_message()


def test_a_viewers_goal_and_estop_are_dropped_an_operators_goal_moves(
    trajectory: None,
    stack: tuple[str, Processes],
    secure: Path,
    viewer: zenoh.Session,
    operator: zenoh.Session,
    device: Latest,
) -> None:
    state = Latest(viewer, KEYS.joints_state)
    try:
        assert wait_until(lambda: state.get() is not None, 5)
        start = np.degrees(state.get()["positions"])
        home = HOME_DEG
        queries = (
            (KEYS.trajectory_goal, goal(home)),
            (KEYS.trajectory_cancel, {}),
            (KEYS.estop, {}),
            (KEYS.config_dh, None),
        )
        for key, request in queries:
            with pytest.raises(bus.RemoteError) as refused:
                bus.call(viewer, key, request, timeout=1.0)
            assert refused.value.code == "no_reply", f"{key} answered a viewer"
        time.sleep(1.0)
        assert np.allclose(np.degrees(state.get()["positions"]), start, atol=0.5), "a viewer's goal moved the arm"
        assert not device.get()["estop"]

        as_viewer = {bus.ZENOH_CONFIG_ENV: str(secure / "viewer.json5")}
        seen = json.loads(armctl("state", "--json", "--connect", stack[0], env=as_viewer).stdout)
        assert np.allclose(list(seen["joints_deg"].values()), start, atol=0.5)
        assert seen["pose_from"] == "arm file"  # no kinematics service in this stack
        x, y, z, _ = ArmModel.seed().pose(np.radians(list(seen["joints_deg"].values())))
        assert np.allclose([seen["pose"][k] for k in ("x_mm", "y_mm", "z_mm")], np.array([x, y, z]) * 1e3)

        reply = bus.call(operator, KEYS.trajectory_goal, goal(home))
        assert reply.get("goal"), reply
        assert wait_until(lambda: np.allclose(np.degrees(state.get()["positions"]), home, atol=1.0), 10), state.get()
    finally:
        state.close()


def test_up_secure_runs_the_stack_logged_in_and_only_operators_move_it(secure: Path) -> None:
    """`armctl up --secure DIR`: the launcher and its services log in as the services' role;
    the CLI moves the arm with the operator's config and is dropped with the viewer's."""
    procs = Processes()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    as_viewer = {bus.ZENOH_CONFIG_ENV: str(secure / "viewer.json5")}
    as_operator = {bus.ZENOH_CONFIG_ENV: str(secure / "operator.json5")}
    try:
        up = Lines(start_argv(procs, launcher.armctl_argv("up", "--secure", str(secure), "--listen", endpoint)))
        up.wait("ready —", 60)
        anonymous = armctl("status", "--connect", endpoint)
        assert anonymous.returncode == 1 and bus.ZENOH_CONFIG_ENV in anonymous.stderr
        operator = login(endpoint, secure / "operator.json5")
        try:
            first_state(operator, "arm0")
            refused = armctl("move", *map(str, TARGET_DEG), "--connect", endpoint, env=as_viewer)
            assert refused.returncode != 0
            assert reaches(operator, "arm0", HOME_DEG, 1.0), "a viewer's move moved the arm"
            moved = armctl("move", *map(str, TARGET_DEG), "--connect", endpoint, env=as_operator)
            assert moved.returncode == 0, moved.stdout + moved.stderr
            assert reaches(operator, "arm0", TARGET_DEG)
        finally:
            operator.close()
    finally:
        procs.stop_all()
