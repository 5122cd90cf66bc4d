"""Benchmark skd_detector online: a 10 Hz KITTI stream over DDS, and the time to first keypoints.

    .venv/bin/python scripts/bench_detector_stream.py [--seconds 300] [--rate 10]
        [--data ../shared/data/kitti00] [--startup] [--registration] [--json OUT.json]
        [--fastdds-profile config/fastdds_large_clouds.xml | none] [-p name:=value ...]

A bench, not a test. The detector runs as its console script at the shipped defaults in its own
process (input QoS reliable, as the README advises for multi-MB clouds; ``-p`` adds parameters);
this process publishes KITTI scans 0-5 in a loop at ``--rate`` and receives ``skd/keypoints``.
Reported: scans published / answered, processed rate, end-to-end latency percentiles (publish to
keypoints received, same host), the detector's own counters, its CPU use (cores) and the machine's
load. ``--registration`` also runs ``skd_registration`` (shipped defaults) on the detector's
``skd/descriptors`` and reports its rate and latency (publish to ``skd/odometry`` received) and CPU
use the same way. ``--startup`` first measures the time from starting the executable to the
first keypoints, cold (after ``drop_caches`` where allowed) and then warm, while scans stream
at the same rate. ``--fastdds-profile`` (default: the shipped ``config/fastdds_large_clouds.xml``)
is exported as ``FASTRTPS_DEFAULT_PROFILES_FILE`` to this process (the publisher) and the nodes;
``none`` keeps Fast DDS's defaults (a 512 KB shared-memory segment, which loses clouds).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'test'))

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from ros_helpers import (  # noqa: E402
    LifecycleClient,
    RosTester,
    kitti_clouds,
    node_process,
    random_domain,
)
from sensor_msgs.msg import PointCloud2  # noqa: E402

TOPIC = '/bench/points'


def parser() -> argparse.ArgumentParser:
    """Build the command line (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument('--seconds', type=float, default=300.0, help='stream length (s)')
    p.add_argument('--rate', type=float, default=10.0, help='scans per second')
    p.add_argument('--data', type=Path, default=ROOT.parent / 'shared' / 'data' / 'kitti00')
    p.add_argument('--startup', action='store_true', help='also time cold and warm starts')
    p.add_argument('--registration', action='store_true', help='also run skd_registration')
    p.add_argument('--json', type=Path, default=None, help='also write the results here')
    p.add_argument(
        '--fastdds-profile',
        default=str(ROOT / 'config' / 'fastdds_large_clouds.xml'),
        help="Fast DDS XML profile for every participant, or 'none' for Fast DDS's defaults",
    )
    p.add_argument('-p', dest='params', action='append', default=[], help='extra name:=value')
    return p


def load_clouds(data: Path) -> list[PointCloud2]:
    """KITTI scans 000000-000005 as PointCloud2 (x, y, z, intensity)."""
    files = sorted(data.glob('00000[0-5].bin'))
    if not files:
        raise SystemExit(f'{data}: no KITTI scans 000000-000005.bin (see ../shared/data/README)')
    return kitti_clouds(files, 'velo_link')


class Stream:
    """Publishes scans at a fixed rate with unique stamps; records send and receive times."""

    def __init__(self, tester: RosTester, clouds: list[PointCloud2], rate: float) -> None:
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.tester, self.clouds, self.period = tester, clouds, 1.0 / rate
        self.publisher = tester.node.create_publisher(PointCloud2, TOPIC, reliable)
        self.sent: dict[tuple[int, int], float] = {}
        self.received: dict[tuple[int, int], float] = {}
        self.odometry: dict[tuple[int, int], float] = {}
        tester.node.create_subscription(PointCloud2, '/skd/keypoints', self._on_keypoints, 10)
        tester.node.create_subscription(Odometry, '/skd/odometry', self._on_odometry, 10)
        self.count = 0

    def _on_keypoints(self, msg: PointCloud2) -> None:
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        self.received.setdefault(stamp, time.monotonic())

    def _on_odometry(self, msg: Odometry) -> None:
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        self.odometry.setdefault(stamp, time.monotonic())

    def run(self, seconds: float, stop_when_answered: bool = False) -> None:
        """Publish for ``seconds`` (or until the first answer), keeping the rate."""
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            if stop_when_answered and self.received:
                return
            msg = self.clouds[self.count % len(self.clouds)]
            stamp = (100_000 + self.count // 10, (self.count % 10) * 100_000_000)
            msg.header.stamp = Time(sec=stamp[0], nanosec=stamp[1])
            self.sent[stamp] = time.monotonic()
            self.publisher.publish(msg)
            self.count += 1
            next_at = start + self.count * self.period
            self.tester.spin_until(lambda: False, max(0.0, next_at - time.monotonic()))

    def latencies_ms(self, received: dict[tuple[int, int], float] | None = None) -> np.ndarray:
        """End-to-end latency of every answered scan (keypoints, or the ``received`` given)."""
        received = self.received if received is None else received
        pairs = [(t, self.sent[s]) for s, t in received.items() if s in self.sent]
        return np.array([(got - sent) * 1e3 for got, sent in pairs])


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process (``/proc/<pid>/stat``)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def drop_page_cache() -> bool:
    """Flush the OS page cache (root on Linux) so the next start reads from disk, if allowed."""
    try:
        subprocess.run(['sync'], check=True)
        Path('/proc/sys/vm/drop_caches').write_text('3\n')
        return True
    except OSError:
        return False


def time_to_first_keypoints(clouds: list[PointCloud2], rate: float, extra: list[str]) -> float:
    """Seconds from starting ``skd_detector`` to the first keypoints it publishes."""
    tester = RosTester(random_domain(), 'bench_startup')
    try:
        stream = Stream(tester, clouds, rate)
        start = time.monotonic()
        with node_process('skd_detector', ['-r', f'points:={TOPIC}', *extra], 'bench_startup'):
            stream.run(180.0, stop_when_answered=True)
        if not stream.received:
            raise SystemExit('no keypoints within 180 s of the start (see build/test_logs)')
        return min(stream.received.values()) - start
    finally:
        tester.close()


def stream_benchmark(
    clouds: list[PointCloud2], args: argparse.Namespace, extra: list[str]
) -> dict:
    """Run the detector on a ``--rate`` stream for ``--seconds``; return the figures."""
    tester = RosTester(random_domain(), 'bench_stream')
    try:
        diagnostics = tester.inbox(DiagnosticArray, '/diagnostics')
        stream = Stream(tester, clouds, args.rate)
        command = ['-r', f'points:={TOPIC}', *extra]
        with contextlib.ExitStack() as nodes:
            proc = nodes.enter_context(node_process('skd_detector', command, 'bench_stream'))
            procs = {'detector': proc}
            if args.registration:
                procs['registration'] = nodes.enter_context(
                    node_process('skd_registration', [], 'bench_stream_registration')
                )
            for name in ('skd_detector', 'skd_registration')[: len(procs)]:
                if not LifecycleClient(tester, name).wait_for('active', 180):
                    raise SystemExit(f'{name} did not become active (see build/test_logs)')
            stream.run(30.0, stop_when_answered=True)  # discovery and the first scan: not timed
            stream.sent.clear(), stream.received.clear(), stream.odometry.clear()
            cpu0 = {k: cpu_seconds(p.pid) for k, p in procs.items()}
            load0, t0, own0 = os.getloadavg(), time.monotonic(), time.process_time()
            stream.run(args.seconds)
            elapsed, load1 = time.monotonic() - t0, os.getloadavg()
            own = time.process_time() - own0
            cpu1 = {k: cpu_seconds(p.pid) for k, p in procs.items()}
            tester.spin_until(lambda: False, 5.0)  # the last answers and diagnostics
        status = [s for a in diagnostics for s in a.status if s.name.endswith('keypoints')]
        counters = {v.key: v.value for v in status[-1].values} if status else {}
        result = {
            'seconds': round(elapsed, 1),
            'published': len(stream.sent),
            **_rate(stream.latencies_ms(), elapsed),
            'detector_cpu_cores': round((cpu1['detector'] - cpu0['detector']) / elapsed, 2),
            'publisher_cpu_cores': round(own / elapsed, 2),  # this process: publish + receive
            'answered_per_30s': _per_window(stream.received.values(), t0, elapsed, 30.0),
            'loadavg_1min': [round(load0[0], 2), round(load1[0], 2)],
            'detector_counters': counters,
        }
        if args.registration:
            result['registration'] = {
                **_rate(stream.latencies_ms(stream.odometry), elapsed),
                'cpu_cores': round((cpu1['registration'] - cpu0['registration']) / elapsed, 2),
            }
        return result
    finally:
        tester.close()


def _per_window(times, start: float, elapsed: float, window: float) -> list[int]:
    """Answers received in each ``window`` s of the stream (a steady rate or where it fell)."""
    counts = np.histogram(list(times), bins=np.arange(start, start + elapsed + window, window))
    return [int(c) for c in counts[0]]


def _rate(latency: np.ndarray, elapsed: float) -> dict:
    """Answered count, processed rate and latency percentiles of one output."""
    return {
        'answered': len(latency),
        'processed_hz': round(len(latency) / elapsed, 2),
        'latency_ms': {
            q: round(float(np.percentile(latency, p)), 1)
            for q, p in (('p50', 50), ('p90', 90), ('p99', 99), ('max', 100))
        }
        if len(latency)
        else {},
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark(s) and print the results as JSON."""
    args = parser().parse_args(argv)
    if args.fastdds_profile != 'none':  # before the first participant: Fast DDS reads it then
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = args.fastdds_profile
    clouds = load_clouds(args.data)
    extra = ['-p', 'qos_reliability:=reliable']
    for value in args.params:
        extra += ['-p', value]
    results: dict = {
        'host': os.uname().nodename,
        'cpus': os.cpu_count(),
        'extra': extra,
        'fastdds_profile': args.fastdds_profile,
    }
    if args.startup:
        cold = drop_page_cache()
        results['startup_s'] = {
            'cold' if cold else 'first (page cache not dropped: not allowed)': round(
                time_to_first_keypoints(clouds, args.rate, extra), 2
            ),
            'warm': round(time_to_first_keypoints(clouds, args.rate, extra), 2),
        }
    if args.seconds > 0:
        results['stream'] = stream_benchmark(clouds, args, extra)
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
