"""Build script: pip-installable and an ament_python package for colcon."""

from setuptools import find_packages, setup

PACKAGE = "fluo_calib"

# Console scripts of this package; each is a ``module:main`` with ``--help``.
CONSOLE_SCRIPTS = [
    "calibration_node = fluo_calib.nodes.calibration_node:main",
]

# What this package plugs into the application (fluo_common.plugins): graph roles, `fluo` verbs
# and `fluo eval` stages, each naming a spec in the light module fluo_calib/plugin.py.
PLUGINS: dict[str, list[str]] = {
    "fluo.roles": [
        "calibration = fluo_calib.plugin:CALIBRATION_ROLE",
    ],
    "fluo.verbs": [
        "calibrate = fluo_calib.plugin:CALIBRATE_VERB",
    ],
    "fluo.eval": [
        "sync = fluo_calib.plugin:SYNC_EVAL",
        "projection = fluo_calib.plugin:PROJECTION_EVAL",
    ],
}

setup(
    name=PACKAGE,
    version="0.1.0",
    description="X-ray camera calibration: intrinsics, PnP, tube-cluster updates, sync and projection checks.",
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
