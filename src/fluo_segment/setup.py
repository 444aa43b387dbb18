"""Build script: pip-installable and an ament_python package for colcon."""

from setuptools import find_packages, setup

PACKAGE = "fluo_segment"

# Console scripts of this package; each is a ``module:main`` with ``--help``.
CONSOLE_SCRIPTS = [
    "segmentation_node = fluo_segment.nodes.segmentation_node:main",
]

# What this package plugs into the application (fluo_common.plugins): graph roles, `fluo` verbs
# and `fluo eval` stages, each naming a spec in the light module fluo_segment/plugin.py.
PLUGINS: dict[str, list[str]] = {
    "fluo.roles": [
        "segmentation = fluo_segment.plugin:SEGMENTATION_ROLE",
    ],
    "fluo.verbs": [
        "segment = fluo_segment.plugin:SEGMENT_VERB",
    ],
    "fluo.eval": [
        "segment = fluo_segment.plugin:SEGMENT_EVAL",
    ],
}

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Femur segmentation with nnU-Net v2: dataset export, training, inference node, classical baseline.",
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
