"""Build script: pip-installable and an ament_python package for colcon."""

from setuptools import find_packages, setup

PACKAGE = "fluo_register"

# Console scripts of this package; each is a ``module:main`` with ``--help``.
CONSOLE_SCRIPTS = [
]

# What this package plugs into the application (fluo_common.plugins): graph roles, `fluo` verbs and
# `fluo eval` stages, each an entry point naming a spec in a light module (nothing registered yet; e.g.
#   "fluo.roles": ["registration = fluo_register.plugin:REGISTRATION_ROLE"],
#   "fluo.verbs": ["register = fluo_register.plugin:REGISTER_VERB"],
#   "fluo.eval": ["register = fluo_register.plugin:REGISTER_EVAL"],
# with fluo_register/plugin.py holding RoleSpec / CommandSpec objects). Bringup needs no edit.
PLUGINS: dict[str, list[str]] = {
    "fluo.roles": [],
    "fluo.verbs": [],
    "fluo.eval": [],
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
