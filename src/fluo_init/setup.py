"""Build script: pip-installable and an ament_python package for colcon."""

from setuptools import find_packages, setup

PACKAGE = "fluo_init"

# Console scripts of this package; each is a ``module:main`` with ``--help``.
CONSOLE_SCRIPTS = [
    "initializer_node = fluo_init.nodes.initializer_node:main",
]

# What this package plugs into the application (fluo_common.plugins): graph roles, `fluo` verbs
# and `fluo eval` stages, each naming a spec in the light module fluo_init/plugin.py.
PLUGINS: dict[str, list[str]] = {
    "fluo.roles": [
        "initializer = fluo_init.plugin:INITIALIZER_ROLE",
    ],
    "fluo.verbs": [],
    "fluo.eval": [
        "init = fluo_init.plugin:INIT_EVAL",
    ],
}

setup(
    name=PACKAGE,
    version="0.1.0",
    description="MoCap-based initial femur pose: reference cubes, rigid alignment, 6-DoF extraction.",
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
