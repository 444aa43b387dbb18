"""Write ``fluo_layout.json``, the Foxglove layout of this project's graph, from the panels below and the
user scripts (``*.ts``) beside this file.

    python docs/foxglove/make_layout.py            # rewrite the layout
    python docs/foxglove/make_layout.py --check    # exit 1 if the committed file differs

The file is Foxglove's layout JSON (what its Layouts menu exports and imports): ``configById`` holds
each panel's settings under an id ``Type!name``, ``layout`` arranges those ids in nested row/column
splits, and ``userNodes`` holds the user scripts, which publish on ``/studio_script/...`` topics.
``tests/test_foxglove_layout.py`` checks that the committed file is what this writes and that it names
only topics of the contract (``fluo_common.topics``) or of its own scripts.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
LAYOUT_FILE = HERE / "fluo_layout.json"
#: user script name -> its source file beside this one
SCRIPTS = {
    "markers_in_mocap": "markers_in_mocap.ts",
    "register_pose_in_cam": "register_pose_in_cam.ts",
    "pairing": "pairing.ts",
    "registration_change": "registration_change.ts",
}


def script_topics(source: str) -> tuple[list[str], str]:
    """The ``inputs`` and the ``output`` a user script declares (``export const inputs = [...]``)."""
    inputs = re.search(r"export const inputs = \[([^\]]*)\]", source)
    output = re.search(r'export const output = "([^"]+)"', source)
    if inputs is None or output is None:
        raise ValueError("a user script must declare `export const inputs = [...]` and `export const output = \"...\"`")
    return re.findall(r'"([^"]+)"', inputs.group(1)), output.group(1)


def _image(topic: str, title: str) -> dict:
    return {"foxglovePanelTitle": title, "imageMode": {"imageTopic": topic}, "cameraState": {}, "followMode":
            "follow-pose", "scene": {}, "transforms": {}, "topics": {}, "layers": {}, "publish": {"type": "point"}}


def _plot(title: str, paths: list[tuple[str, str]]) -> dict:
    return {
        "foxglovePanelTitle": title,
        "paths": [{"value": value, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
                  for value, label in paths],
        "showLegend": True,
        "legendDisplay": "floating",
        "xAxisVal": "timestamp",
        "isSynced": True,
    }


def panels() -> dict[str, dict]:
    """``configById``: every panel's settings."""
    return {
        "Image!overlay": _image("/register/overlay", "Overlay: registered femur outline"),
        "Image!fluoro": _image("/fluoro/image", "Fluoroscopy"),
        "3D!scene": {
            "foxglovePanelTitle": "MoCap markers, camera and femur (frame mocap)",
            "followTf": "mocap",
            "followMode": "follow-none",
            "cameraState": {"distance": 4.0, "perspective": True, "phi": 60.0, "thetaOffset": 45.0,
                            "target": [0.0, 0.0, 0.8], "targetOffset": [0.0, 0.0, 0.0],
                            "targetOrientation": [0.0, 0.0, 0.0, 1.0], "fovy": 45.0, "near": 0.01, "far": 100.0},
            "scene": {"transforms": {"showLabel": True, "axisScale": 0.2}},
            "transforms": {"frame:mocap": {"visible": True}, "frame:cam": {"visible": True}},
            "topics": {
                "/calib/camera": {"visible": True},
                "/studio_script/mocap_markers": {"visible": True},
                "/studio_script/register_pose": {"visible": True, "type": "axis", "axisScale": 0.1},
            },
            "layers": {"grid": {"layerId": "foxglove.Grid", "visible": True, "frameId": "mocap", "size": 4,
                                "divisions": 8, "position": [0, 0, 0], "rotation": [0, 0, 0]}},
            "publish": {"type": "point"},
            "imageMode": {},
        },
        "Plot!pairing": _plot("Pairing: clock offset and skipped frames", [
            ("/studio_script/pairing.offset_ms", "exposure - image stamp (ms)"),
            ("/studio_script/pairing.skipped", "frames skipped before this pair"),
        ]),
        "Plot!registration": _plot("Registration: change from the initial pose", [
            ("/studio_script/registration_change.translation_mm", "translation (mm)"),
            ("/studio_script/registration_change.rotation_deg", "rotation (deg)"),
        ]),
        "DiagnosticSummary!status": {"foxglovePanelTitle": "Node status (/fluo/status)",
                                     "topicToRender": "/fluo/status", "minLevel": 0, "pinnedIds": [],
                                     "hardwareIdFilter": "", "sortByLevel": True},
        "DiagnosticStatusPanel!status": {"foxglovePanelTitle": "Node status, values", "topicToRender": "/fluo/status",
                                         "selectedHardwareId": "", "selectedName": "registration",
                                         "collapsedSections": []},
    }


def arrangement() -> dict:
    """``layout``: images on the left, the 3-D scene in the middle, plots and status on the right."""
    images = {"direction": "column", "first": "Image!overlay", "second": "Image!fluoro", "splitPercentage": 50}
    plots = {"direction": "column", "first": "Plot!pairing", "second": "Plot!registration", "splitPercentage": 50}
    status = {"direction": "column", "first": "DiagnosticSummary!status", "second": "DiagnosticStatusPanel!status",
              "splitPercentage": 40}
    right = {"direction": "column", "first": plots, "second": status, "splitPercentage": 60}
    middle = {"direction": "row", "first": "3D!scene", "second": right, "splitPercentage": 50}
    return {"direction": "row", "first": images, "second": middle, "splitPercentage": 34}


def layout() -> dict:
    """The whole layout file's content."""
    nodes = {}
    for name, file in SCRIPTS.items():
        nodes[name] = {"name": name, "sourceCode": (HERE / file).read_text(encoding="utf-8")}
    return {
        "configById": panels(),
        "globalVariables": {},
        "userNodes": nodes,
        "playbackConfig": {"speed": 1.0},
        "layout": arrangement(),
    }


def render() -> str:
    return json.dumps(layout(), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the committed layout differs")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        same = LAYOUT_FILE.is_file() and LAYOUT_FILE.read_text(encoding="utf-8") == text
        print(f"{LAYOUT_FILE.name}: {'up to date' if same else 'differs from make_layout.py; rerun it'}")
        return 0 if same else 1
    LAYOUT_FILE.write_text(text, encoding="utf-8")
    print(f"wrote {LAYOUT_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
