"""The params files (config/sim.yaml, the stand-in graph; config/yam.yaml, the robot profile): every
section is a registered node, every key one of its parameters, every value valid."""

import dataclasses
import importlib
from importlib.metadata import distribution

import pytest
import yaml

from skipvla_ros import params, rosenv

def node_params_class(module):
    """The params dataclass a node module declares (``params.declare(self, XParams)``)."""
    found = [v for k, v in vars(module).items() if k.endswith("Params") and dataclasses.is_dataclass(v)
             and v.__module__ == module.__name__]
    assert len(found) == 1, f"{module.__name__}: expected one *Params dataclass, found {found}"
    return found[0]


def registered_nodes() -> dict[str, str]:
    """Executable name -> ``module:function`` of the installed package's console scripts (setup.py NODES)."""
    return {ep.name: ep.value for ep in distribution("skipvla_ros").entry_points
            if ep.group == "console_scripts" and ep.value.startswith("skipvla_ros.nodes.")}


@pytest.mark.parametrize("profile", ["sim.yaml", "yam.yaml"])
def test_every_section_configures_a_registered_node(profile):
    data = yaml.safe_load(open(rosenv.config_path(profile)))
    nodes = registered_nodes()
    for name, section in data.items():
        assert name in nodes, f"{profile}: {name!r} is not a node of setup.py ({sorted(nodes)})"
        cls = node_params_class(importlib.import_module(nodes[name].split(":")[0]))
        values = section["ros__parameters"]
        fields = {f.name for f in dataclasses.fields(cls)}
        assert set(values) <= fields, f"{profile} {name}: unknown parameters {sorted(set(values) - fields)}"
        params.validate(cls(**values))


def test_the_robot_profile_drives_the_real_arm():
    data = yaml.safe_load(open(rosenv.config_path("yam.yaml")))
    driver = data["yam_driver"]["ros__parameters"]
    assert driver["sim"] is False and driver["channel"]
    assert "sim_arm" not in data
