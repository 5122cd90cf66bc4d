"""What both nodes share: the one-slot mailbox and its worker, QoS, counters, main().

The executor thread never runs inference or RANSAC: a subscription callback only puts the newest
message into a :class:`Worker`'s one-slot mailbox; the worker takes it, processes it and
publishes. When messages arrive faster than they are processed, the newest replaces the waiting
one (a drop, counted); there is never more than one message waiting.

Under :func:`spin` (the console scripts) the worker loop runs on the main thread and the executor
on a thread of its own: PyTorch's OpenMP ops called from a thread other than the main one ran
about half as fast on our 2-core CPU (``Pipeline.run`` 291 ms on the main thread, 538 ms on a
``threading.Thread``; docs/RESULTS.md). A node used without :func:`spin` keeps a worker thread.
"""

from __future__ import annotations

import queue
import signal
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Header
from threadpoolctl import threadpool_limits

SIGNAL_POLL_S = 0.2
RELIABILITY = {
    'best_effort': ReliabilityPolicy.BEST_EFFORT,
    'reliable': ReliabilityPolicy.RELIABLE,
}


class Mailbox:
    """A one-slot mailbox: :meth:`put` replaces a waiting item, :meth:`take` blocks for one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._closed = False

    def put(self, item: Any) -> bool:
        """Store ``item``; return True when it replaced an item nobody had taken (a drop)."""
        with self._cond:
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
    """Runs worker loops, one after the other, on the thread that calls :meth:`run`."""

    def __init__(self) -> None:
        self._loops: queue.Queue[Callable[[], None]] = queue.Queue()
        self._thread: threading.Thread | None = None

    def submit(self, loop: Callable[[], None]) -> None:
        """Queue ``loop`` to run on the runner's thread."""
        self._loops.put(loop)

    def is_current(self) -> bool:
        """Whether the calling thread is the one running the loops."""
        return self._thread is threading.current_thread()

    def run(self, keep_going: Callable[[], bool]) -> None:
        """Run the submitted loops while ``keep_going()``; wake up regularly for signals."""
        self._thread = threading.current_thread()
        while keep_going():
            try:
                loop = self._loops.get(timeout=SIGNAL_POLL_S)
            except queue.Empty:
                continue
            loop()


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

    Subclasses set ``_stats`` (with 'received' and 'dropped' counters), create ``_worker`` on
    activation and ``_outputs`` (name -> lifecycle publisher) on configuration, and implement
    ``_release_active`` / ``_release_configured`` (calling ``_destroy_outputs``).
    """

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        self.finalized = False
        self.loop_runner: LoopRunner | None = None  # set by spin(): worker loops on main
        self._worker: Worker | None = None
        self._outputs: dict[str, Any] = {}
        super().__init__(node_name, **kwargs)

    def _offer(self, msg: Any) -> None:
        """Executor thread: hand the newest message to the worker (a waiting one is dropped)."""
        self._stats.count('received')
        if self._worker.mailbox.put((msg, monotonic_ms())):
            self._stats.count('dropped')

    def _stop_worker(self) -> None:
        if self._worker is not None:
            self._worker.stop()
            self._worker = None

    def _destroy_outputs(self) -> None:
        for publisher in self._outputs.values():
            self.destroy_lifecycle_publisher(publisher)
        self._outputs = {}

    def _release_active(self) -> None:
        raise NotImplementedError

    def _release_configured(self) -> None:
        raise NotImplementedError

    def on_shutdown(self, state: Any) -> TransitionCallbackReturn:
        """Release whatever the current state owns."""
        self._release_active()
        self._release_configured()
        self.finalized = True
        return TransitionCallbackReturn.SUCCESS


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


def spin(node_class: Callable[[], LifecycleNode], args: Sequence[str] | None = None) -> None:
    """Run a lifecycle node; configure and activate it at once when its ``autostart`` is true.

    SIGINT and SIGTERM end the spin while the ROS context is still valid, so the node goes
    through its shutdown transition (releasing what its state owns, joining its worker) before
    rclpy shuts down. The node class defines the ``autostart`` parameter and a ``finalized`` flag
    (set by its ``on_shutdown``), so the shutdown transition runs exactly once.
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
        if node.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            node.trigger_activate()
        else:
            node.get_logger().error('autostart: configure failed; the node stays unconfigured')
    executor = SingleThreadedExecutor()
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
        runner.run(spinner.is_alive)  # the worker loops, on the main thread, until interrupted
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        spinner.join()
        if not node.finalized:
            node.trigger_shutdown()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if failure:
        raise failure[0]


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)
