"""What fluo_init plugs into the application (entry points of its ``setup.py``).

Light on purpose: the application imports this module to list roles and stages, so it names the node
and the evaluation as strings and imports nothing but :mod:`fluo_common.plugins`.
"""

from __future__ import annotations

from fluo_common.plugins import ORDER_INITIALIZER, CommandSpec, RoleSpec

__all__ = ["INITIALIZER_ROLE", "INIT_EVAL"]

#: Role ``initializer``: the MoCap-based initial femur pose (/init/pose).
INITIALIZER_ROLE = RoleSpec(
    node="fluo_init.nodes.initializer_node:InitializerNode",
    order=ORDER_INITIALIZER,
    help="MoCap-based initial femur pose (/init/pose)",
    # a frame refused for a stated reason (no markers) has no /init/pose: after a restart such a frame
    # before the successor was up counts as lost too
    frame_topics=("/sync/markers", "/init/pose"),
    # --fast: it finishes each frame on receipt (reports 0 outstanding), so this holds the replay back only
    # while it is restarting after a crash (the runner reports every frame outstanding for it meanwhile)
    fast_backlog=1,
)

#: ``fluo eval init SESSION``.
INIT_EVAL = CommandSpec("fluo_init.evaluate", "MoCap-based initial pose vs truth (thesis 3.2)")
