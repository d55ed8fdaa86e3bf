"""`python -m armctl.services.kinematics`: fk, ik and the Jacobian as zenoh queryables, the DH table at
runtime, and the end-effector pose of every measured joint state.

The maths is armctl/shared/arm.py; this process decodes, calls it, encodes. The DH table can be replaced
while running (config/dh set): the new table is validated with the arm file's rules, swapped in
whole, and announced by a put on config/dh so the trajectory service and every TUI switch too.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

from armctl.client import transport
from armctl.services import bus
from armctl.shared import codec
from armctl.shared.arm import ArmModel
from armctl.shared.config import ArmConfig, ConfigError
from armctl.shared.keys import ArmKeys
from armctl.shared.messages import kinematics as msg
from armctl.shared.messages.joints import JointState
from armctl.signals import wait_for_stop

SERVICE = "kinematics"
Publish = Callable[[dict[str, Any]], None]


def log(text: str) -> None:
    print(f"{SERVICE}: {text}", file=sys.stderr, flush=True)


class KinematicsService:
    """The request handlers; `announce(map)` publishes a DH change, `publish_pose(map)` a pose."""

    def __init__(self, config: ArmConfig, announce: Publish, publish_pose: Publish) -> None:
        self.config = config
        self.model = ArmModel.from_config(config)
        self.version = 1  # the arm file's table; each accepted set adds one
        self._announce = announce
        self._publish_pose = publish_pose
        self._lock = threading.Lock()  # orders DH changes; readers take self.model once per request

    def fk(self, request: dict[str, Any]) -> dict[str, Any]:
        q = msg.decode_joint_request(request)
        model = self.model
        transform = model.fk(q)
        return msg.fk_reply(transform, model.pose_of(transform))

    def jacobian(self, request: dict[str, Any]) -> dict[str, Any]:
        q = msg.decode_joint_request(request)
        model = self.model
        return msg.jacobian_reply(model.jacobian(q), model.manipulability(q))

    def ik(self, request: dict[str, Any]) -> dict[str, Any]:
        """An unreachable pose is a success: the reply says why nothing was chosen."""
        decoded = msg.decode_ik_request(request)
        model = self.model
        if isinstance(decoded, msg.IkBatchRequest):
            return msg.ik_batch_reply(model.ik_batch(decoded.poses, decoded.current))
        return msg.ik_reply(model.ik(decoded.x, decoded.y, decoded.z, decoded.phi, decoded.current))

    def announce(self) -> None:
        """Publish the table in use: after a (re)start too, so a client left on a runtime table
        that this process no longer has hears of it."""
        with self._lock:
            self._announce(msg.dh_message(self.config.dh, self.version))

    def config_dh(self, request: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            changed = msg.decode_dh_request(request, self.config)
            if changed is None:
                return msg.dh_message(self.config.dh, self.version)
            self.config, self.model, self.version = changed, ArmModel.from_config(changed), self.version + 1
            reply = msg.dh_message(changed.dh, self.version)
            self._announce(reply)  # under the lock: announcements go out in version order
        log(f"DH table version {self.version} in use and announced")
        return reply

    def on_joint_state(self, message: dict[str, Any]) -> None:
        state = JointState.from_message(message)
        pose = self.model.pose(state.positions)
        self._publish_pose(msg.Pose(state.stamp, pose[:3], float(pose[3]), state.positions).to_message())


def run(config: ArmConfig, keys: ArmKeys, connect: Sequence[str]) -> None:
    session = transport.open_session(connect)
    poses = bus.SourcedPublisher(session, keys.pose)
    announcements = bus.SourcedPublisher(session, keys.config_dh)
    service = KinematicsService(
        config,
        announce=lambda m: announcements.put(codec.encode(m)),
        publish_pose=lambda m: poses.put(codec.encode(m)),
    )
    gateway = bus.PeerFilter(session, keys, "gateway")  # joints/state: from it only

    def on_state(message: dict[str, Any]) -> None:
        service.on_joint_state(message)

    declared: list[Any] = [
        poses,
        announcements,
        session.declare_queryable(keys.fk, bus.serve(service.fk, "fk", log)),
        session.declare_queryable(keys.ik, bus.serve(service.ik, "ik", log)),
        session.declare_queryable(keys.jacobian, bus.serve(service.jacobian, "jacobian", log)),
        session.declare_queryable(keys.config_dh, bus.serve(service.config_dh, "config/dh", log)),
        gateway.subscriber,
        session.declare_subscriber(keys.joints_state, bus.subscriber_callback("joints/state", on_state, log, gateway)),
    ]
    declared += bus.declare_alive(session, keys, SERVICE)
    service.announce()
    log(f"serving arm {keys.arm} ({config.source})")
    try:
        wait_for_stop()
    finally:
        transport.close_all(session, reversed(declared))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m armctl.services.kinematics", description=__doc__.splitlines()[0])
    transport.add_common_args(parser)
    args = parser.parse_args(argv)
    try:
        config, keys, connect = transport.resolve(args)
    except ConfigError as exc:
        parser.exit(2, f"{SERVICE}: {exc}\n")
    run(config, keys, connect)
    return 0


if __name__ == "__main__":
    sys.exit(main())
