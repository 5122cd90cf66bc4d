"""skd_detector under faults, over real DDS, each node a process from its console script.

Bad weights, refused parameters, hostile bursts, lifecycle churn under a live stream, and
shutdown from every state by SIGINT and SIGTERM. Six detector processes (started at once, so
their start-ups overlap) cover the six (state, signal) shutdown pairs; each ends with exit code 0
and no traceback in its log.
"""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip('rclpy')
from hostile import good_cloud, hostile_cloud  # noqa: E402
from ros_helpers import (  # noqa: E402
    LifecycleClient,
    ParameterClient,
    RosTester,
    node_process,
    random_domain,
    read_log,
)
from sensor_msgs.msg import PointCloud2  # noqa: E402
from test_detector_node import START_TIMEOUT_S, Probe  # noqa: E402

from skd_ros.nn.featnet import DEFAULT_WEIGHTS  # noqa: E402
from skd_ros.nn.skd_net import DEFAULT_SKD_WEIGHTS  # noqa: E402

ARGS = ['-p', 'detector:=featnet', '-p', 'num_keypoints:=64', '-p', 'num_candidates:=512',
        '-p', 'max_points:=4096', '-p', 'qos_reliability:=reliable']  # fmt: skip
COUNTED = ('dropped', 'malformed', 'empty', 'processed', 'errors')  # one per received scan
BURST_HZ = 100.0  # hostile clouds sent per second


class Foreign:
    """A class the weights loader must never unpickle."""


@pytest.fixture(scope='module')
def tester():
    tester = RosTester(random_domain(), 'faults_tester')
    try:
        yield tester
    finally:
        tester.close()


@pytest.fixture(scope='module')
def bad_weights(tmp_path_factory) -> dict[str, Path]:
    """Weights files that must not load: truncated, corrupt (flipped bytes), foreign."""
    root = tmp_path_factory.mktemp('bad_weights')
    data = DEFAULT_WEIGHTS.read_bytes()
    files = {name: root / f'{name}.pt' for name in ('truncated', 'corrupt', 'object', 'model')}
    files['truncated'].write_bytes(data[: len(data) // 2])
    middle = len(data) // 2
    flipped = bytes(b ^ 0xA5 for b in data[middle : middle + 4096])
    files['corrupt'].write_bytes(data[:middle] + flipped + data[middle + 4096 :])
    torch.save({'config': {}, 'state_dict': Foreign()}, files['object'])
    files['model'].write_bytes(DEFAULT_SKD_WEIGHTS.read_bytes())  # a valid file of another model
    return files


def detector_args(name: str, *extra: str) -> list[str]:
    return [*ARGS, *extra, '-r', f'__node:={name}', '-r', f'points:=/{name}/points',
            '-r', f'skd/keypoints:=/{name}/keypoints',
            '-r', f'skd/descriptors:=/{name}/descriptors']  # fmt: skip


def probe_for(tester: RosTester, name: str) -> Probe:
    probe = Probe(tester, f'/{name}/points', name)
    probe.keypoints = tester.inbox(PointCloud2, f'/{name}/keypoints')
    probe.descriptors = tester.inbox(PointCloud2, f'/{name}/descriptors')
    return probe


def stop(process, sig: signal.Signals, name: str) -> None:
    """Send `sig`; the node must exit 0 with no traceback (threads joined, nothing leaked)."""
    stop_all({name: (process, sig)})


def stop_all(plans: dict[str, tuple[subprocess.Popen, signal.Signals]]) -> None:
    """Send each node its signal, then wait for all: they shut down at the same time."""
    for process, sig in plans.values():
        process.send_signal(sig)
    for name, (process, _) in plans.items():
        assert process.wait(timeout=30) == 0, read_log(name)
        assert 'Traceback' not in read_log(name), read_log(name)


def thread_count(pid: int) -> int:
    return len(list(Path(f'/proc/{pid}/task').iterdir()))


PLANS = {  # bad weights kind -> (a part of the reason, the state to shut down from, the signal)
    'truncated': ('not a torch weights file', 'unconfigured', signal.SIGINT),
    'corrupt': ('fails its CRC check', 'unconfigured', signal.SIGTERM),
    'object': ('not a valid FeatNet weights file', 'inactive', signal.SIGINT),
    'model': ('not a valid FeatNet weights file', 'inactive', signal.SIGTERM),
}


@pytest.fixture(scope='module')
def processes(tester, bad_weights):
    """Start the module's six detector processes at once: their start-ups (imports) overlap.

    Name -> process: w_<kind> (autostart:=false, a bad weights file of each PLANS kind),
    f_active (autostarted) and f_churn (autostart:=false).
    """
    launches = {
        f'w_{kind}': detector_args(f'w_{kind}', '-p', 'autostart:=false',
                                   '-p', f'featnet_weights:={bad_weights[kind]}')
        for kind in PLANS
    }  # fmt: skip
    launches['f_active'] = detector_args('f_active')
    launches['f_churn'] = detector_args('f_churn', '-p', 'autostart:=false')
    with ExitStack() as stack:
        yield {
            name: stack.enter_context(node_process('skd_detector', args, name))
            for name, args in launches.items()
        }


def test_bad_weights_fail_configure_and_unconfigured_or_inactive_shutdowns_are_clean(
    tester, bad_weights, processes
):
    """Each bad file: configure fails with the reason and the node stays unconfigured.

    Then the four processes shut down from unconfigured and inactive, by SIGINT and SIGTERM.
    """
    for kind, (reason, final, _) in PLANS.items():
        name = f'w_{kind}'
        lifecycle = LifecycleClient(tester, name)
        assert lifecycle.wait_for('unconfigured', START_TIMEOUT_S), read_log(name)
        assert lifecycle.change('configure') is False, kind
        assert lifecycle.state() == 'unconfigured', kind
        log = read_log(name)
        assert 'configure failed' in log and reason in log, (kind, log)
        # At runtime the executor reads only the zip's directory: a truncated file is refused
        # with the reason; the others are found when the model loads (as just above).
        (result,) = tester.set_parameters(name, featnet_weights=str(bad_weights[kind]))
        if kind == 'truncated':
            assert not result.successful and reason in result.reason, result.reason
        else:
            assert result.successful, (kind, result.reason)
        if final == 'inactive':
            (result,) = tester.set_parameters(name, featnet_weights=str(DEFAULT_WEIGHTS))
            assert result.successful, result.reason
            assert lifecycle.change('configure')
            assert lifecycle.state() == 'inactive'
    stop_all({f'w_{kind}': (processes[f'w_{kind}'], sig) for kind, (_, _, sig) in PLANS.items()})


@pytest.fixture(scope='module')
def active(tester, processes):
    """Wait for the autostarted detector; at the end it is stopped from active by SIGTERM."""
    name, process = 'f_active', processes['f_active']
    assert LifecycleClient(tester, name).wait_for('active', START_TIMEOUT_S), read_log(name)
    yield probe_for(tester, name), process, name
    stop(process, signal.SIGTERM, name)


def test_runtime_parameters_are_refused_with_the_reason(active, tester, bad_weights):
    _, _, name = active
    refused = {  # parameter -> (value, a word of the reason)
        'num_keypoints': ('many', 'type'),
        'voxel_size': (-0.5, 'range'),
        'max_points': (0, 'range'),
        'nms_radius': (float('nan'), 'nan'),
        'score_threshold': (float('nan'), 'nan'),
        'max_range': (0.0, 'min_range'),  # not above min_range
        'device': ('tpu', 'cpu'),
        'detector': ('SKD', 'must be one of'),
        'featnet_weights': ('/nonexistent/featnet.pt', 'existing weights file'),
        'skd_weights': (str(bad_weights['truncated']), 'not a torch weights file'),
        'seed': (-1, '>= 0'),
        'max_input_points': (2.5, 'type'),
        'frame_id': (7, 'type'),
        'qos_depth': (3, 'read-only'),
    }
    for parameter, (value, word) in refused.items():
        (result,) = tester.set_parameters(name, **{parameter: value})
        assert not result.successful, parameter
        assert word.lower() in result.reason.lower(), (parameter, result.reason)
    (result,) = tester.set_parameters(name, num_keypoints=32)
    assert result.successful, result.reason
    tester.set_parameters(name, num_keypoints=64)


def test_a_bad_weights_file_at_runtime_is_counted_and_the_running_pipeline_kept(
    active, tester, bad_weights
):
    """Files that pass the executor's check fail the rebuild: counted, logged, pipeline kept.

    The parameter reads back the weights in effect (the shipped ones: '') afterwards.
    """
    probe, _, name = active
    parameters = ParameterClient(tester, name)
    assert probe.request(good_cloud()), read_log(name)
    failures = probe.wait_counter('rebuild_failures', 0)
    try:
        for kind, reason in (
            ('corrupt', 'fails its CRC check'),
            ('object', 'not a valid FeatNet weights file'),
            ('model', 'not a valid FeatNet weights file'),
        ):
            (result,) = tester.set_parameters(name, featnet_weights=str(bad_weights[kind]))
            assert result.successful, (kind, result.reason)
            output = probe.request(good_cloud())  # the rebuild fails; the running pipeline answers
            assert output, (kind, read_log(name))
            assert output[0].width == 64, kind
            failures += 1
            assert probe.wait_counter('rebuild_failures', failures) == failures, kind
            log = read_log(name)
            assert 'new parameters not applied' in log and reason in log, (kind, log)
            assert parameters.get('featnet_weights') == [''], kind
    finally:
        tester.set_parameters(name, featnet_weights='')


def counters(probe: Probe) -> dict[str, int]:
    return {c: probe.counter(c) for c in ('received', *COUNTED)}


def accounted(
    probe: Probe, after_ns: int, before: dict[str, int] | None = None
) -> dict[str, int] | None:
    """Counters (less ``before``) of a report made after ``after_ns`` (``time.time_ns()``).

    None until such a report accounts for every received scan.
    """
    latest = probe.latest()
    if latest is None or latest[0] <= after_ns:
        return None
    now = {k: v - (before or {}).get(k, 0) for k, v in counters(probe).items()}
    return now if now['received'] == sum(now[c] for c in COUNTED) else None


def test_a_hostile_burst_is_counted_and_a_good_scan_answered_after(active):
    probe, process, _ = active
    assert probe.request(good_cloud()), read_log('f_active')
    answered = time.time_ns()
    before = probe.tester.spin_until(lambda: accounted(probe, answered), 30.0)  # a baseline
    assert before, counters(probe)
    rng = np.random.default_rng(14)
    sent = 200
    start = time.monotonic()
    for n in range(sent):  # 100 Hz: the worker reads many; the mailbox drops the rest
        probe.publish(hostile_cloud(rng))
        time.sleep(max(0.0, start + (n + 1) / BURST_HZ - time.monotonic()))
    assert probe.request(good_cloud(seed=1)), read_log('f_active')  # the newest: last in
    assert process.poll() is None
    answered = time.time_ns()
    delta = probe.tester.spin_until(lambda: accounted(probe, answered, before), 30.0)
    assert delta, (before, counters(probe))
    # Reliable keep-last-10 lets the publisher overwrite unsent scans: most arrive, not all.
    assert sent // 2 < delta['received'] <= sent + 3, delta
    assert delta['malformed'] > 0 and delta['processed'] >= 1, delta
    assert delta['errors'] == 0, read_log('f_active')


def test_lifecycle_churn_under_a_live_stream_then_sigint_from_active(tester, processes):
    name, process = 'f_churn', processes['f_churn']
    cycles = 12
    lifecycle = LifecycleClient(tester, name)
    assert lifecycle.wait_for('unconfigured', START_TIMEOUT_S), read_log(name)
    probe = probe_for(tester, name)
    publisher = tester.node.create_publisher(PointCloud2, f'/{name}/points', 10)
    stopped = threading.Event()
    scan = good_cloud(2000)

    def stream() -> None:  # ~10 Hz from a thread, while the test drives the lifecycle
        while not stopped.wait(0.1):
            publisher.publish(scan)

    thread = threading.Thread(target=stream, daemon=True)
    thread.start()
    threads = []
    try:
        for cycle in range(cycles):
            seen = len(probe.keypoints)
            assert lifecycle.change('configure'), (cycle, read_log(name))
            assert lifecycle.change('activate'), (cycle, read_log(name))
            # The stream's newest scan wins the mailbox: wait for any output of this cycle.
            answered = tester.spin_until(lambda s=seen: len(probe.keypoints) > s, 60.0)
            assert answered, (cycle, read_log(name))
            assert lifecycle.change('deactivate'), cycle
            assert lifecycle.change('cleanup'), cycle
            assert lifecycle.state() == 'unconfigured'
            threads.append(thread_count(process.pid))
        # No thread left per cycle: a leak adds one every cycle (11 over the run). A short-lived
        # thread is seen now and then, and a pool (the executor's, DDS's) may start one more
        # thread late in the run: allow two in all.
        assert threads[-1] - threads[0] <= 2, threads
        graph = tester.node.count_publishers
        assert tester.spin_until(lambda: graph(f'/{name}/keypoints') == 0, 30.0) is not None
        seen = len(probe.keypoints)
        assert lifecycle.change('configure') and lifecycle.change('activate')
        assert tester.spin_until(lambda: len(probe.keypoints) > seen, 60.0), read_log(name)
    finally:
        stopped.set()
        thread.join()
    stop(process, signal.SIGINT, name)
    assert read_log(name).count('configured:') == cycles + 1
