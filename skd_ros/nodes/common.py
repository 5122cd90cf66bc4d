"""What both nodes share: parameters, the one-slot mailbox, its worker, lifecycle, QoS, main().

The executor thread never runs inference or RANSAC: a subscription callback only puts the newest
message into a :class:`Worker`'s one-slot mailbox; the worker takes it, processes it and
publishes. When messages arrive faster than they are processed, the newest replaces the waiting
one (a drop, counted); there is never more than one message waiting.

Under :func:`spin` (the console scripts) the worker loop runs on the main thread and the executor
on a thread of its own: PyTorch's OpenMP ops called from a thread other than the main one ran
about half as fast on a 2-core CPU. A node used without :func:`spin` keeps a worker thread.

Parameters (:class:`ParameterBinding`): the executor only checks a change, cheaply; the worker
builds an accepted one before its next scan. Loading files for a configuration (weights, a map)
and saving a map run on the main thread too, while the executor thread that asked waits: the
executor is a :class:`NodeExecutor` (two threads) whose lifecycle services are reentrant, so
the node keeps answering ``get_state`` and the parameter services while it loads.
"""

from __future__ import annotations

import math
import queue
import signal
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleNodeMixin, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Header
from threadpoolctl import threadpool_limits

SIGNAL_POLL_S = 0.2
# one thread for a transition that waits (a configuration loading), one for everything else
EXECUTOR_THREADS = 2
RELIABILITY = {
    'best_effort': ReliabilityPolicy.BEST_EFFORT,
    'reliable': ReliabilityPolicy.RELIABLE,
}
T = TypeVar('T')


@dataclass(frozen=True)
class ParameterSpec:
    """A declared parameter: default, description, read-only flag, (low, high) range or None."""

    default: Any
    description: str
    read_only: bool = False
    range: tuple[float, float] | None = None

    def descriptor(self) -> ParameterDescriptor:
        """Return the descriptor: an integer range for an int default, else a float range."""
        ranges: dict[str, Any] = {}
        if self.range is not None:
            low, high = self.range
            if isinstance(self.default, int):
                ranges['integer_range'] = [IntegerRange(from_value=low, to_value=high, step=1)]
            else:
                ranges['floating_point_range'] = [
                    FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)
                ]
        return ParameterDescriptor(
            description=self.description, read_only=self.read_only, **ranges
        )


class ParameterBinding:
    """A node's parameters, declared from a table, bound to its config dataclass.

    The executor only checks a change: rclpy the types, ranges and read-only flags, here NaN,
    ``config_from`` (the config's own validation, ValueError) and ``check`` (the changed values,
    cheaply: a file's header, never its whole contents). An accepted change that touches
    ``config_names`` becomes the pending config, under a lock; the worker thread :meth:`take`-s
    it before its next scan and builds what it needs there. A change whose build fails is
    :meth:`revert`-ed: the parameters read back the configuration in effect.
    """

    def __init__(
        self,
        node: Node,
        table: Mapping[str, ParameterSpec],
        config_names: Collection[str],
        config_from: Callable[[dict[str, Any]], Any],
        check: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self._node = node
        self._names = tuple(config_names)
        self._config_from = config_from
        self._check = check
        self._lock = threading.Lock()
        self._pending: tuple[Any, dict[str, Any]] | None = None  # (config, its values)
        self._taken: dict[str, Any] = {}  # the values of the change the worker took last
        self._in_effect: dict[str, Any] = {}  # the values of the configuration in effect
        for name, spec in table.items():
            node.declare_parameter(name, spec.default, spec.descriptor())
        node.add_on_set_parameters_callback(self._validate)
        node.add_post_set_parameters_callback(self._accepted)

    def configure(self) -> Any:
        """Return the config of the current parameters (ValueError if invalid).

        A change accepted from now on is pending: it is cleared before the parameters are read,
        so a change made while the configuration loads is applied from the first scan.
        """
        with self._lock:
            self._pending = None
        values = self._values()
        config = self._config_from(values)
        self._in_effect = self._taken = values
        return config

    def take(self) -> Any:
        """Worker thread: return the config of the last accepted change not yet taken, or None."""
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return None
        config, self._taken = pending
        return config

    def applied(self) -> None:
        """Worker thread: the change last taken is in effect now."""
        self._in_effect = self._taken

    def revert(self) -> None:
        """Worker thread: set back the parameters of a change whose build failed.

        Only those still at the failed value: a change accepted since stays, and is built next.
        """
        back = [
            Parameter(name, value=value)
            for name, value in self._in_effect.items()
            if self._taken.get(name) != value
            and self._node.get_parameter(name).value == self._taken[name]
        ]
        if back:
            self._node.set_parameters(back)

    def _values(self) -> dict[str, Any]:
        return {name: self._node.get_parameter(name).value for name in self._names}

    def _validate(self, parameters: list[Parameter]) -> SetParametersResult:
        """Executor: refuse, with the reason, a NaN or what the config or ``check`` refuses."""
        for p in parameters:
            if isinstance(p.value, float) and math.isnan(p.value):
                return SetParametersResult(successful=False, reason=f'{p.name}: NaN is no value')
        changes = {p.name: p.value for p in parameters if p.name in self._names}
        if changes:
            try:
                self._config_from({**self._values(), **changes})
                if self._check is not None:
                    self._check(changes)
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _accepted(self, parameters: list[Parameter]) -> None:
        """Executor: make an accepted config change the pending config."""
        if not any(p.name in self._names for p in parameters):
            return
        values = self._values()
        config = self._config_from(values)
        with self._lock:
            self._pending = config, values
        self._node.get_logger().info(
            'parameters changed: '
            + ', '.join(f'{p.name}={p.value}' for p in parameters)
            + ' (applied from the next scan)'
        )


class Mailbox:
    """A one-slot mailbox: :meth:`put` replaces a waiting item, :meth:`take` blocks for one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._closed = False

    def put(self, item: Any) -> bool:
        """Store ``item``; return True when it replaced an item nobody had taken (a drop).

        Once closed, the item is ignored (an executor callback may still be finishing).
        """
        with self._cond:
            if self._closed:
                return False
            dropped = self._item is not None
            self._item = item
            self._cond.notify()
        return dropped

    def take(self) -> Any:
        """Wait for an item and return it; return None once the mailbox is closed."""
        with self._cond:
            while self._item is None and not self._closed:
                self._cond.wait()
            item, self._item = self._item, None
            return None if self._closed else item

    def close(self) -> None:
        """Wake the taker and make every later :meth:`take` return None."""
        with self._cond:
            self._closed = True
            self._item = None
            self._cond.notify_all()


class LoopRunner:
    """Runs worker loops and other work, one after the other, on the thread calling :meth:`run`."""

    def __init__(self) -> None:
        self._loops: queue.Queue[Callable[[], None]] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._stopped = threading.Event()

    def submit(self, loop: Callable[[], None]) -> None:
        """Queue ``loop`` to run on the runner's thread."""
        self._loops.put(loop)

    def call(self, work: Callable[[], T]) -> T:
        """Run ``work`` on the runner's thread, wait, and return its result (or raise its error).

        Called from the runner's thread, ``work`` runs at once; once the runner has stopped,
        RuntimeError, so that no caller waits for ever.
        """
        if self.is_current():
            return work()
        done: Future[T] = Future()

        def job() -> None:
            try:
                done.set_result(work())
            except Exception as exc:  # noqa: BLE001 - handed to the caller
                done.set_exception(exc)
            except BaseException:  # an interrupt ends the runner: the caller must not wait
                done.set_exception(RuntimeError('interrupted'))
                raise

        self.submit(job)
        while True:
            try:
                return done.result(timeout=SIGNAL_POLL_S)
            except TimeoutError:
                if self._stopped.is_set() and not done.done():
                    raise RuntimeError('the node is shutting down') from None

    def is_current(self) -> bool:
        """Whether the calling thread is the one running the loops."""
        return self._thread is threading.current_thread()

    def run(self, keep_going: Callable[[], bool]) -> None:
        """Run the submitted loops while ``keep_going()``; wake up regularly for signals."""
        self._thread = threading.current_thread()
        try:
            while keep_going():
                try:
                    loop = self._loops.get(timeout=SIGNAL_POLL_S)
                except queue.Empty:
                    continue
                loop()
        finally:
            self._stopped.set()


class Worker:
    """Calls ``handle(item)`` for each item taken from its mailbox (own thread or a runner's).

    With a :class:`LoopRunner` the loop runs on the runner's thread (the main thread under
    :func:`spin`); without one, on a daemon thread of its own.
    """

    def __init__(
        self, name: str, handle: Callable[[Any], None], runner: LoopRunner | None = None
    ) -> None:
        self.mailbox = Mailbox()
        self._handle = handle
        self._runner = runner
        self._finished = threading.Event()
        if runner is None:
            threading.Thread(target=self._loop, name=name, daemon=True).start()
        else:
            runner.submit(self._loop)

    def _loop(self) -> None:
        try:
            while (item := self.mailbox.take()) is not None:
                self._handle(item)
        finally:
            self._finished.set()

    def stop(self) -> None:
        """Close the mailbox and wait for the item in progress, if any, to finish.

        On the runner's own thread nothing is in progress (its loop has ended, or never began
        and now ends at once), so there is nothing to wait for.
        """
        self.mailbox.close()
        if self._runner is not None and self._runner.is_current():
            return
        self._finished.wait()


class ScanStats:
    """Thread-safe counters and a window of recent latencies, for diagnostics and logs."""

    def __init__(self, counters: Sequence[str], window: int = 100) -> None:
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(counters, 0)
        self._latency_ms: deque[float] = deque(maxlen=window)

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to counter ``name``."""
        with self._lock:
            self._counts[name] += n

    def latency(self, ms: float) -> None:
        """Record one scan's latency in milliseconds."""
        with self._lock:
            self._latency_ms.append(ms)

    def snapshot(self) -> tuple[dict[str, int], float | None]:
        """Return (a copy of the counters, the median of the recent latencies or None)."""
        with self._lock:
            latencies = list(self._latency_ms)
            counts = dict(self._counts)
        return counts, statistics.median(latencies) if latencies else None


class ScanNode(LifecycleNode):
    """The lifecycle shape both nodes share: a worker fed the newest scan, lifecycle outputs.

    Subclasses set ``_stats`` (counters 'received', 'dropped' and 'rebuild_failures') and
    ``_binding`` (a :class:`ParameterBinding`), and implement ``_build`` (what a configuration
    owns; off the executor), ``_create_outputs`` (``_outputs``: name -> lifecycle publisher),
    ``_reconfigure`` (worker: apply an accepted change), ``_process`` (worker: one scan),
    ``_release_active`` and ``_release_configured`` (calling ``_destroy_outputs``).

    One transition at a time: a ``change_state`` request while another transition runs, or one
    the current state does not have, is answered ``success: false`` (rclpy would raise, and
    stop the executor).
    """

    RELIABILITY_PARAMETERS: tuple[str, ...] = ('qos_reliability',)

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        self.finalized = False
        self.loop_runner: LoopRunner | None = None  # set by spin(): worker loops on main
        self._worker: Worker | None = None
        self._outputs: dict[str, Any] = {}
        self._config: Any = None
        self._transition = threading.Lock()
        # LifecycleNode.__init__ does not pass a callback group on: the lifecycle services are
        # reentrant so that get_state answers while a transition waits for its load
        Node.__init__(self, node_name, **kwargs)
        LifecycleNodeMixin.__init__(self, callback_group=ReentrantCallbackGroup())
        self._change_state = self._service_change_state.callback
        self._service_change_state.callback = self._on_change_state

    # ----------------------------------------------------------------- lifecycle
    def on_configure(self, state: Any) -> TransitionCallbackReturn:
        """Check the parameters, build what the configuration owns (off the executor), publish."""
        try:
            for name in self.RELIABILITY_PARAMETERS:
                check_reliability(name, self.get_parameter(name).value)
            config = self._binding.configure()
            self._off_executor(lambda: self._build(config))
        except Exception as exc:  # noqa: BLE001 - any load failure must be a FAILURE, logged
            self._release_configured()
            self.get_logger().error(f'configure failed: {type(exc).__name__}: {exc}')
            return TransitionCallbackReturn.FAILURE
        self._config = config
        self._create_outputs()
        self.get_logger().info(f'configured: {config}')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: Any) -> TransitionCallbackReturn:
        """Release whatever the current state owns."""
        self._release_active()
        self._release_configured()
        self.finalized = True
        return TransitionCallbackReturn.SUCCESS

    def autostart(self) -> None:
        """Configure and activate (spin() runs this on the main thread, the executor spinning)."""
        with self._transition:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()
            else:
                self.get_logger().error('autostart: configure failed; the node stays unconfigured')

    def finish(self) -> None:
        """Go through the shutdown transition once, after the transition in progress, if any."""
        with self._transition:
            if self.finalized:
                return
            try:
                self.trigger_shutdown()
            except _rclpy.RCLError:  # interrupted inside a transition: release directly
                self.on_shutdown(None)

    def _on_change_state(self, request: Any, response: Any) -> Any:
        """Executor: the ``change_state`` service, one transition at a time (class docstring)."""
        if not self._transition.acquire(blocking=False):
            self.get_logger().warning('transition refused: another one is in progress')
            response.success = False
            return response
        try:
            return self._change_state(request, response)
        except _rclpy.RCLError as exc:  # no such transition from the current state
            self.get_logger().warning(f'transition refused: {exc}')
            response.success = False
            return response
        finally:
            self._transition.release()

    def _off_executor(self, work: Callable[[], T]) -> T:
        """Run ``work`` (file loading, model building) on the loop runner's thread; wait for it.

        Under spin() the executor thread that waits is one of several, so the node keeps
        answering; without a runner (a node used without spin()) ``work`` runs here.
        """
        return work() if self.loop_runner is None else self.loop_runner.call(work)

    # ----------------------------------------------------------------- scans
    def _start_worker(self) -> None:
        self._worker = Worker(f'{self.get_name()}_worker', self._take_scan, self.loop_runner)

    def _offer(self, msg: Any) -> None:
        """Executor thread: hand the newest message to the worker (a waiting one is dropped)."""
        worker = self._worker  # None once a deactivation on another executor thread stopped it
        if worker is None:
            return
        self._stats.count('received')
        if worker.mailbox.put((msg, monotonic_ms())):
            self._stats.count('dropped')

    def _take_scan(self, item: tuple[Any, float]) -> None:
        """Worker thread: apply an accepted parameter change, then process the scan.

        A change that cannot be built keeps the previous configuration (counted, logged) and
        its parameters are set back to the values in effect.
        """
        config = self._binding.take()
        if config is not None and config != self._config:
            try:
                self._reconfigure(config)
            except Exception as exc:  # noqa: BLE001 - keep the running configuration, say why
                self._stats.count('rebuild_failures')
                self.get_logger().error(
                    'new parameters not applied, keeping the previous configuration: '
                    f'{type(exc).__name__}: {exc}'
                )
                self._binding.revert()
            else:
                self._binding.applied()
        elif config is not None:
            self._binding.applied()
        self._process(item)

    def _stop_worker(self) -> None:
        if self._worker is not None:
            self._worker.stop()
            self._worker = None

    def _destroy_outputs(self) -> None:
        for publisher in self._outputs.values():
            self.destroy_lifecycle_publisher(publisher)
        self._outputs = {}

    # ----------------------------------------------------------------- subclasses
    def _build(self, config: Any) -> None:
        raise NotImplementedError

    def _create_outputs(self) -> None:
        raise NotImplementedError

    def _reconfigure(self, config: Any) -> None:
        raise NotImplementedError

    def _process(self, item: tuple[Any, float]) -> None:
        raise NotImplementedError

    def _release_active(self) -> None:
        raise NotImplementedError

    def _release_configured(self) -> None:
        raise NotImplementedError


def check_reliability(name: str, value: str) -> None:
    """Raise ValueError unless ``value`` names a reliability of :data:`RELIABILITY`."""
    if value not in RELIABILITY:
        raise ValueError(f'{name}={value!r}: use one of {sorted(RELIABILITY)}')


def input_qos(reliability: str, depth: int) -> QoSProfile:
    """QoS of an input subscription: keep-last ``depth``, volatile, the given reliability."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=RELIABILITY[reliability]
    )


def output_qos(depth: int) -> QoSProfile:
    """QoS of the outputs: reliable keep-last, matched by best-effort and reliable readers."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE
    )


def diagnostic_array(
    stamp: Any, name: str, level: bytes, message: str, values: dict[str, Any]
) -> DiagnosticArray:
    """One DiagnosticStatus (``hardware_id`` = node name) wrapped in a DiagnosticArray."""
    status = DiagnosticStatus(
        level=level,
        name=name,
        message=message,
        hardware_id=name.split(':')[0],
        values=[KeyValue(key=key, value=str(value)) for key, value in values.items()],
    )
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])


def monotonic_ms() -> float:
    """Milliseconds on the monotonic clock (for latencies)."""
    return time.monotonic() * 1e3


class _StartingPool(ThreadPoolExecutor):
    """A thread pool whose ``submit`` returns once the job has started on one of its threads."""

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> Future[T]:
        """Queue ``fn(*args, **kwargs)`` and wait until a pool thread has begun it."""
        started = threading.Event()

        def run() -> T:
            started.set()
            return fn(*args, **kwargs)

        job = super().submit(run)
        started.wait()
        return job


class NodeExecutor(MultiThreadedExecutor):
    """rclpy's MultiThreadedExecutor, handing each callback over only once it has started.

    Jazzy's rclpy yields a callback again while it waits in the pool's queue (fixed upstream
    in rclpy PR 1547), so its loop spins and contends for the GIL with the worker: at 10 Hz the
    detector's latency p90 doubled. Waiting for the start closes that window.
    """

    def __init__(self, num_threads: int) -> None:
        super().__init__(num_threads=num_threads)
        self._executor.shutdown()
        self._executor = _StartingPool(num_threads)


def spin(node_class: Callable[[], ScanNode], args: Sequence[str] | None = None) -> None:
    """Run a lifecycle node; configure and activate it at once when its ``autostart`` is true.

    The executor spins on a thread of its own from the start, so the node answers while
    autostart loads. SIGINT and SIGTERM end the spin while the ROS context is still valid, so
    the node goes through its shutdown transition (releasing what its state owns, joining its
    worker) before rclpy shuts down. The node class defines the ``autostart`` parameter.
    """
    # numpy's BLAS threads spin between calls: on tiny matrices they only burn the cores the
    # pipeline and DDS need (the registration node used 1.1 cores at 10 Hz, 0.15 with one)
    threadpool_limits(limits=1, user_api='blas')
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    node = node_class()
    runner = node.loop_runner = LoopRunner()
    if node.get_parameter('autostart').value:
        runner.submit(node.autostart)
    executor = NodeExecutor(EXECUTOR_THREADS)
    executor.add_node(node)
    stop = threading.Event()
    failure: list[BaseException] = []

    def spin_executor() -> None:
        try:
            while not stop.is_set():
                executor.spin_once(timeout_sec=SIGNAL_POLL_S)
        except BaseException as exc:  # noqa: BLE001 - re-raised on the main thread below
            failure.append(exc)

    spinner = threading.Thread(target=spin_executor, name='executor', daemon=True)
    spinner.start()
    try:
        runner.run(spinner.is_alive)  # autostart, then the worker loops, until interrupted
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        spinner.join()
        node.finish()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if failure:
        raise failure[0]


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)
