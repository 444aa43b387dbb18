"""Which roles a run starts: the discovered registry (:func:`fluo_common.plugins.roles`), in start order.

Every package declares its roles in its own ``setup.py`` (entry-point group ``fluo.roles``); the runner
names only bringup's own roles (:mod:`fluo_mocap_bringup.plugin`). A role whose node module does not
import in this build is skipped with a note, unless it was asked for by name.
"""

from __future__ import annotations

from fluo_common.plugins import RoleSpec
from fluo_common.plugins import roles as discovered_roles
from fluo_mocap_bringup.plugin import RECORDER
from fluo_mocap_bringup.ros.runner.config import RunConfig

__all__ = ["select_roles"]


def select_roles(config: RunConfig) -> tuple[dict[str, RoleSpec], list[str]]:
    """The roles of this run and the ones skipped.

    Parameters
    ----------
    config : RunConfig
        ``nodes`` (the roles asked for, else every non-optional one) and ``record`` (adds the recorder).

    Returns
    -------
    roles : dict
        role -> :class:`RoleSpec`, in start order; each node class imports.
    skipped : list of str
        ``"role (reason)"`` of the roles left out because this build lacks them.

    Raises
    ------
    ValueError
        ``--nodes`` names an unknown role (the message lists the known ones).
    RuntimeError
        A role asked for (``--nodes``, ``--record``) is not available in this build.
    """
    registry = discovered_roles()
    if config.nodes:
        wanted = list(config.nodes)
        unknown = [r for r in wanted if r not in registry]
        if unknown:
            raise ValueError(f"--nodes: unknown role(s) {', '.join(unknown)}; roles: {', '.join(registry)}")
        if config.record and RECORDER not in wanted:
            wanted.append(RECORDER)
        explicit = True
    else:
        wanted = [r for r, p in registry.items()
                  if (r == RECORDER and config.record) or (r != RECORDER and not (p.spec and p.spec.optional))]
        explicit = False
    selected: dict[str, RoleSpec] = {}
    skipped: list[str] = []
    for role, plugin in registry.items():  # start order
        if role not in wanted:
            continue
        missing = plugin.error  # the entry point itself did not load: its reason
        if plugin.spec is not None:
            try:
                plugin.spec.load_class()
            except ModuleNotFoundError as exc:
                missing = str(exc.name)
        if missing is None:
            selected[role] = plugin.spec
            continue
        if role == RECORDER and config.record:
            raise RuntimeError(f"--record: the MCAP recorder is not available in this build ({missing})")
        if explicit:
            raise RuntimeError(f"--nodes: role {role!r} is not available in this build ({missing})")
        skipped.append(f"{role} ({missing} not available)" if plugin.spec is not None else f"{role} ({missing})")
    return selected, skipped
