"""Helpers for the node tests: node processes, a test node in pytest, lifecycle and parameters.

Each test module picks a random ROS_DOMAIN_ID (``isolated_domain``) so tests of other
developers running at the same time on this machine do not see each other's topics.
"""

from __future__ import annotations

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

import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter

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


@contextmanager
def ros_context(domain: int) -> Iterator[None]:
    """Init rclpy on ``domain`` (also exported for subprocesses) and shut it down afterwards."""
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    rclpy.init(domain_id=domain)
    try:
        yield
    finally:
        rclpy.try_shutdown()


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


def spin_until(node: Node, predicate: Callable[[], Any], timeout: float) -> Any:
    """Spin ``node`` until ``predicate()`` is truthy (returned) or ``timeout`` s pass (None)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        rclpy.spin_once(node, timeout_sec=0.05)
    return predicate() or None


def call(node: Node, client: Any, request: Any, timeout: float = 30.0) -> Any:
    """Call a service (waiting for it) and return the response; fail the test on timeout."""
    assert client.wait_for_service(timeout_sec=timeout), f'service {client.srv_name} not found'
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    assert future.done(), f'service {client.srv_name} did not answer in {timeout} s'
    return future.result()


class LifecycleClient:
    """The lifecycle services of one node: ``get_state``, ``change_state``."""

    def __init__(self, node: Node, target: str) -> None:
        self._node = node
        self._get = node.create_client(GetState, f'/{target}/get_state')
        self._change = node.create_client(ChangeState, f'/{target}/change_state')

    def state(self) -> str:
        """Return the target's current state label ('unconfigured', 'inactive', 'active', ...)."""
        return call(self._node, self._get, GetState.Request()).current_state.label

    def change(self, transition: str, timeout: float = 60.0) -> bool:
        """Trigger ``transition`` (a TRANSITIONS key); return whether it succeeded."""
        request = ChangeState.Request()
        request.transition.id = TRANSITIONS[transition]
        return call(self._node, self._change, request, timeout).success


def set_parameters(node: Node, target: str, **values: Any) -> list[Any]:
    """Set parameters of ``target`` through its ``set_parameters`` service; return the results."""
    client = node.create_client(SetParameters, f'/{target}/set_parameters')
    request = SetParameters.Request()
    request.parameters = [
        Parameter(name, value=value).to_parameter_msg() for name, value in values.items()
    ]
    try:
        return list(call(node, client, request).results)
    finally:
        node.destroy_client(client)
