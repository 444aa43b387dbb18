"""Build script: pip-installable and an ament_python package for colcon."""

from setuptools import find_packages, setup

PACKAGE = "fluo_mocap_bringup"

# Console scripts of this package; each is a ``module:main`` with ``--help``.
CONSOLE_SCRIPTS = [
    "fluo = fluo_mocap_bringup.cli:main",
    "recorder_node = fluo_mocap_bringup.nodes.recorder_node:main",
    "mocap_replay_node = fluo_mocap_bringup.nodes.mocap_replay_node:main",
    "fluoro_replay_node = fluo_mocap_bringup.nodes.fluoro_replay_node:main",
    "sync_node = fluo_mocap_bringup.nodes.sync_node:main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Session readers, phantom generator, replay, sync, MCAP recorder and player, runner, fluo CLI.",
    packages=find_packages(exclude=["test", "tests"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    python_requires=">=3.11",
    license="Apache-2.0",
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
