"""The README's parameter tables say what the nodes declare and what config/*.yaml ships.

Each node is built in-process (a real rclpy context, no executor): its declared parameters and
their defaults are read back and compared, name by name, with the README table and the YAML.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.context import Context

from skd_ros.nodes.detector_node import DetectorNode
from skd_ros.nodes.registration_node import RegistrationNode

ROOT = Path(__file__).resolve().parents[1]
ROS_OWN = {'use_sim_time', 'start_type_description_service'}  # every rclpy node declares them


def _readme_table(node: str) -> dict[str, str]:
    """``parameter -> default`` of the table under the README's ``## <node>`` heading."""
    section = ROOT.joinpath('README.md').read_text().split(f'\n## {node}\n', 1)[1]
    section = section.split('\n## ', 1)[0]
    table = section.split('| parameter | default | meaning |', 1)[1].split('\n\n', 1)[0]
    rows = [line for line in table.splitlines()[2:] if line.startswith('|')]
    return {
        m.group(1): m.group(2)
        for m in (re.match(r'\| `([a-z_0-9]+)` \| `([^`]*)` \|', row) for row in rows)
        if m
    } | {'_rows': str(len(rows))}


def _yaml(node: str) -> dict:
    path = ROOT / 'config' / f'{node.removeprefix("skd_")}.yaml'
    return yaml.safe_load(path.read_text())[node]['ros__parameters']


def _written(value) -> str:
    """Return a default as the README writes it (YAML spelling)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    return "''" if value == '' else str(value)


def _declared(node_class) -> dict:
    context = Context()
    rclpy.init(context=context)
    try:
        node = node_class(context=context)
        try:
            names = set(node._parameters) - ROS_OWN
            return {name: node.get_parameter(name).value for name in names}
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


@pytest.mark.parametrize(
    ('node', 'node_class'),
    [('skd_detector', DetectorNode), ('skd_registration', RegistrationNode)],
)
def test_readme_parameter_table_matches_the_node_and_its_yaml(node, node_class):
    table = _readme_table(node)
    rows = int(table.pop('_rows'))
    assert rows == len(table), f'{node}: a README row is not `name` | `default` | ...'
    shipped = _yaml(node)
    declared = _declared(node_class)
    assert set(table) == set(shipped) == set(declared), (
        sorted(set(table) ^ set(declared)),
        sorted(set(shipped) ^ set(declared)),
    )
    for name, value in declared.items():
        assert shipped[name] == value, (name, shipped[name], value)
        assert table[name] == _written(value), (name, table[name], value)
