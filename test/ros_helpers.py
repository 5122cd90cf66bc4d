"""Helpers for the node tests: node processes, a test node in pytest, lifecycle and parameters.

Each test module picks a random ROS_DOMAIN_ID (``isolated_domain``) so tests of other
developers running at the same time on this machine do not see each other's topics.
"""

from __future__ import annotations

import fcntl
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python

BIN = Path(sys.executable).parent
LOG_DIR = Path(__file__).resolve().parents[1] / 'build' / 'test_logs'
TRANSITIONS = {
    'configure': Transition.TRANSITION_CONFIGURE,
    'activate': Transition.TRANSITION_ACTIVATE,
    'deactivate': Transition.TRANSITION_DEACTIVATE,
    'cleanup': Transition.TRANSITION_CLEANUP,
}


def random_domain() -> int:
    """Return a random ROS_DOMAIN_ID in 1..100 (away from the default 0; ROS allows 0..101)."""
    return random.SystemRandom().randint(1, 100)


class RosTester:
    """A test node in its own rclpy context and executor, on a given ROS domain.

    ``ROS_DOMAIN_ID`` is also exported, so node processes started afterwards join the domain.
    """

    def __init__(self, domain: int, name: str = 'skd_tester') -> None:
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self) -> None:
        """Destroy the node and shut the context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def inbox(self, msg_type: Any, topic: str, qos: Any = 10) -> list[Any]:
        """Subscribe to ``topic``; return the list that every message is appended to."""
        messages: list[Any] = []
        self.node.create_subscription(msg_type, topic, messages.append, qos)
        return messages

    def spin_until(self, predicate: Callable[[], Any], timeout: float) -> Any:
        """Spin until ``predicate()`` is truthy (returned) or ``timeout`` s pass (None)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            self.executor.spin_once(timeout_sec=0.05)
        return predicate() or None

    def publish_until(
        self,
        publish: Callable[[], Any],
        predicate: Callable[[Any], Any],
        timeout: float,
        resend_s: float = 10.0,
    ) -> Any:
        """Call ``publish()`` until ``predicate(its result)`` is truthy (returned) or time is up.

        DDS drops what a writer sends before discovery has matched every reader on the way
        (here: tester -> detector -> registration, three processes), so the first message of a
        fresh graph is resent every ``resend_s`` seconds until its output shows up.
        """
        deadline = time.monotonic() + timeout
        while True:
            sent = publish()
            wait = min(resend_s, deadline - time.monotonic())
            value = self.spin_until(lambda sent=sent: predicate(sent), max(wait, 0.0))
            if value or time.monotonic() >= deadline:
                return value

    def call(
        self, client: Any, request: Any, timeout: float = 30.0, resend_s: float | None = None
    ) -> Any:
        """Call a service (waiting for it); fail the test on timeout.

        ``resend_s``, for idempotent requests only: send again when no answer came in that time.
        A service's first answers to a fresh client can be lost while DDS discovery has not yet
        matched the response reader (seen once on a loaded 2-core CI machine: a get_state call
        of a just-started node never answered).
        """
        assert client.wait_for_service(timeout_sec=timeout), f'no service {client.srv_name}'
        deadline = time.monotonic() + timeout
        while True:
            future = client.call_async(request)
            wait = timeout if resend_s is None else min(resend_s, deadline - time.monotonic())
            self.executor.spin_until_future_complete(future, timeout_sec=max(wait, 0.0))
            if future.done():
                return future.result()
            client.remove_pending_request(future)
            assert time.monotonic() < deadline, (
                f'service {client.srv_name} did not answer in {timeout} s'
            )

    def set_parameters(self, target: str, **values: Any) -> list[Any]:
        """Set parameters of ``target`` through its ``set_parameters`` service."""
        client = self.node.create_client(SetParameters, f'/{target}/set_parameters')
        request = SetParameters.Request()
        request.parameters = [
            Parameter(name, value=value).to_parameter_msg() for name, value in values.items()
        ]
        try:
            return list(self.call(client, request).results)
        finally:
            self.node.destroy_client(client)


@contextmanager
def node_process(executable: str, args: list[str], name: str) -> Iterator[subprocess.Popen]:
    """Run a console script from the venv with ``--ros-args`` ``args``; always stop it.

    Output goes to ``build/test_logs/<name>.log`` (printed path on failure).
    """
    LOG_DIR.mkdir(parents=True, exist_ok=True)
    log_path = LOG_DIR / f'{name}.log'
    with open(log_path, 'w') as log:
        process = subprocess.Popen(
            [str(BIN / executable), '--ros-args', *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED='1'),
        )
        try:
            yield process
        finally:
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
                try:
                    process.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


def read_log(name: str) -> str:
    """Return the output so far of the node process started as ``name``."""
    return (LOG_DIR / f'{name}.log').read_text()


class LifecycleClient:
    """The lifecycle services of one node: ``get_state``, ``change_state``."""

    def __init__(self, tester: RosTester, target: str) -> None:
        self._tester = tester
        self._get = tester.node.create_client(GetState, f'/{target}/get_state')
        self._change = tester.node.create_client(ChangeState, f'/{target}/change_state')

    def wait_for(self, label: str, timeout: float) -> bool:
        """Wait until the target's services are up and it is in state ``label``."""
        if not self._get.wait_for_service(timeout_sec=timeout):
            return False
        return bool(self._tester.spin_until(lambda: self.state() == label, timeout))

    def state(self, timeout: float = 30.0) -> str:
        """Return the target's current state label ('unconfigured', 'inactive', 'active', ...).

        Fails the test when no answer comes within ``timeout`` s.
        """
        answer = self._tester.call(self._get, GetState.Request(), timeout, resend_s=5.0)
        return answer.current_state.label

    def change(self, transition: str, timeout: float = 60.0) -> bool:
        """Trigger ``transition`` (a TRANSITIONS key); return whether it succeeded."""
        return self._tester.call(self._change, self._request(transition), timeout).success

    def change_async(self, transition: str) -> Any:
        """Ask for ``transition`` without waiting; return the future of the answer."""
        assert self._change.wait_for_service(timeout_sec=30.0), 'no change_state service'
        return self._change.call_async(self._request(transition))

    @staticmethod
    def _request(transition: str) -> ChangeState.Request:
        request = ChangeState.Request()
        request.transition.id = TRANSITIONS[transition]
        return request


class ParameterClient:
    """The get/set parameter services of one node, over clients kept for the whole test.

    Kept, because a fresh client's first answers can be lost while discovery matches it.
    """

    def __init__(self, tester: RosTester, target: str) -> None:
        self._tester = tester
        self._get = tester.node.create_client(GetParameters, f'/{target}/get_parameters')
        self._set = tester.node.create_client(SetParameters, f'/{target}/set_parameters')

    def get(self, *names: str, timeout: float = 30.0) -> list[Any]:
        """Return the values of ``names``; fail the test when no answer comes in ``timeout`` s."""
        request = GetParameters.Request(names=list(names))
        answer = self._tester.call(self._get, request, timeout, resend_s=5.0)
        return [parameter_value_to_python(value) for value in answer.values]

    def set(self, timeout: float = 30.0, **values: Any) -> list[Any]:
        """Set parameters; return their SetParametersResults (fail after ``timeout`` s)."""
        request = SetParameters.Request()
        request.parameters = [
            Parameter(name, value=value).to_parameter_msg() for name, value in values.items()
        ]
        return list(self._tester.call(self._set, request, timeout).results)


class FileLease:
    """A write lease on a file: another process's open() of it waits until :meth:`release`.

    (Or until the kernel breaks the lease: /proc/sys/fs/lease-break-time, 45 s by default.)
    This makes a node's file load slow, deterministically, without touching the node;
    :meth:`opened` says whether some process has tried to open the file since.
    """

    def __init__(self, path: Path) -> None:
        self._path = path
        self._fd: int | None = None
        self._sigio: Any = None

    def __enter__(self) -> FileLease:
        if int(Path('/proc/sys/fs/lease-break-time').read_text()) < 30:
            pytest.skip('the kernel breaks file leases in under 30 s here')
        self._sigio = signal.signal(signal.SIGIO, signal.SIG_IGN)  # the lease-break notice
        self._fd = os.open(self._path, os.O_RDONLY)
        try:
            fcntl.fcntl(self._fd, fcntl.F_SETLEASE, fcntl.F_WRLCK)
        except OSError as exc:
            self.release()
            pytest.skip(f'no file leases on {self._path}: {exc}')
        return self

    def opened(self) -> bool:
        """Whether another process has tried to open the file (the lease is being broken)."""
        return fcntl.fcntl(self._fd, fcntl.F_GETLEASE) != fcntl.F_WRLCK

    def release(self) -> None:
        """Give the lease up: a waiting open() goes on."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
            signal.signal(signal.SIGIO, self._sigio)

    def __exit__(self, *exc: object) -> None:
        self.release()


def weights_path(tmp_dir: Path) -> Path:
    """Return the shipped 3DFeat-Net weights, or (until they ship) a seeded untrained model's.

    The node tests check plumbing and pose chaining, which do not need a trained descriptor;
    an untrained 3DFeat-Net still registers simulated scans.
    """
    from skd_ros.nn.featnet import DEFAULT_WEIGHTS, FeatNet, FeatNetConfig

    if DEFAULT_WEIGHTS.is_file():
        return DEFAULT_WEIGHTS
    import torch

    torch.manual_seed(0)
    path = tmp_dir / 'featnet_untrained.pt'
    FeatNet(FeatNetConfig()).save(path)
    return path


def simulated_scans(n: int) -> list[tuple[Any, Any]]:
    """``n`` consecutive simulated HDL-64 scans: (structured points, exact 4x4 pose)."""
    from skd_ros.sim.config import SequenceConfig
    from skd_ros.sim.sequence import Sequence

    sequence = Sequence(SequenceConfig(seed=0, n_scans=n, azimuth_steps=1024))
    return [(frame.scan.points, frame.pose) for frame in sequence]


def kitti_clouds(files: list[Path], frame_id: str) -> list[Any]:
    """KITTI ``.bin`` scans as PointCloud2 (x, y, z, intensity), for benches that stream them."""
    import numpy as np
    from std_msgs.msg import Header

    from skd_ros.cloud import create_cloud, points_from_xyz

    clouds = []
    for path in files:
        raw = np.fromfile(path, np.float32).reshape(-1, 4)
        points = points_from_xyz(raw[:, :3], intensity=raw[:, 3])
        clouds.append(create_cloud(Header(frame_id=frame_id), points))
    return clouds


def stamp_of(msg: Any) -> tuple[int, int]:
    """Return the (sec, nanosec) of a message's header stamp."""
    return msg.header.stamp.sec, msg.header.stamp.nanosec
