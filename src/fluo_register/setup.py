"""Build script: pip-installable and an ament_python package for colcon."""

from setuptools import find_packages, setup

PACKAGE = "fluo_register"

# Console scripts of this package; each is a ``module:main`` with ``--help``.
CONSOLE_SCRIPTS = [
    "registration_node = fluo_register.nodes.registration_node:main",
]

# What this package plugs into the application (fluo_common.plugins): graph roles, `fluo` verbs and
# `fluo eval` stages, each naming a spec in the light module fluo_register/plugin.py.
PLUGINS: dict[str, list[str]] = {
    "fluo.roles": [
        "registration = fluo_register.plugin:REGISTRATION_ROLE",
    ],
    "fluo.verbs": [
        "register = fluo_register.plugin:REGISTER_VERB",
    ],
    "fluo.eval": [
        "register = fluo_register.plugin:REGISTER_EVAL",
    ],
}

setup(
    name=PACKAGE,
    version="0.1.0",
    description="2D-3D registration: DRR rendering, similarity metrics, bounded two-stage Powell.",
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
