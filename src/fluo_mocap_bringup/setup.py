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

# What this package plugs into the application (fluo_common.plugins): graph roles, `fluo` verbs
# and `fluo eval` stages, each naming a spec in the light module fluo_mocap_bringup/plugin.py.
PLUGINS: dict[str, list[str]] = {
    "fluo.roles": [
        "mocap_replay = fluo_mocap_bringup.plugin:MOCAP_REPLAY_ROLE",
        "fluoro_replay = fluo_mocap_bringup.plugin:FLUORO_REPLAY_ROLE",
        "sync = fluo_mocap_bringup.plugin:SYNC_ROLE",
        "recorder = fluo_mocap_bringup.plugin:RECORDER_ROLE",
    ],
    "fluo.verbs": [
        "info = fluo_mocap_bringup.plugin:INFO_VERB",
        "phantom = fluo_mocap_bringup.plugin:PHANTOM_VERB",
        "run = fluo_mocap_bringup.plugin:RUN_VERB",
        "bag = fluo_mocap_bringup.plugin:BAG_VERB",
        "eval = fluo_mocap_bringup.plugin:EVAL_VERB",
        "demo = fluo_mocap_bringup.plugin:DEMO_VERB",
    ],
    "fluo.eval": [],
}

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
    entry_points={"console_scripts": CONSOLE_SCRIPTS, **PLUGINS},
)
