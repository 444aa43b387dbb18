"""ROS parameters declared from a frozen config dataclass (fluo_common.ros.params), with real rclpy."""

from __future__ import annotations

from dataclasses import dataclass, fields

import pytest

import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH)

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402

from fluo_common.ros.params import ConfigParameterError, config_parameters, declare_config  # noqa: E402

pytestmark = pytest.mark.ros


@dataclass(frozen=True)
class DemoConfig:
    """A config with every supported kind of field."""

    rate_hz: float = 15.0
    window: int = 100
    enabled: bool = True
    mode: str = "fast"
    labels: tuple[str, ...] = ()
    period_ns: int | None = None
    gains: tuple[float, ...] = (1.0, 2.0)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        if self.mode not in ("fast", "slow"):
            raise ValueError(f"mode must be one of fast, slow; got {self.mode!r}")


def _node(ctx, **params):
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    return rclpy.create_node("params_test", context=ctx, parameter_overrides=overrides)


def test_defaults_come_from_the_dataclass(ctx):
    node = _node(ctx)
    try:
        cfg = declare_config(node, DemoConfig)
        assert cfg == DemoConfig()
        assert node.get_parameter("rate_hz").value == 15.0 and node.get_parameter("window").value == 100
        assert node.get_parameter("gains").value == [1.0, 2.0]
        assert not node.has_parameter("nothing")
        # frozen config: the parameter is read-only once read
        assert not node.set_parameters([Parameter("window", value=5)])[0].successful
    finally:
        node.destroy_node()


def test_overrides_apply_and_an_int_for_a_double_is_taken(ctx):
    node = _node(ctx, rate_hz=30, window=7, enabled=False, mode="slow", labels=["/a", "/b"], period_ns=5,
                 gains=[3.0, 4.5])
    try:
        cfg = declare_config(node, DemoConfig)
        assert cfg == DemoConfig(rate_hz=30.0, window=7, enabled=False, mode="slow", labels=("/a", "/b"),
                                 period_ns=5, gains=(3.0, 4.5))
        assert isinstance(cfg.rate_hz, float)
    finally:
        node.destroy_node()


def test_prefix_names_exclude_and_values(ctx):
    node = _node(ctx, **{"demo.rate": 2.0, "demo.window": 3})
    try:
        cfg = declare_config(node, DemoConfig, prefix="demo.", names={"rate_hz": "rate"}, exclude=("gains",),
                             values={"mode": "slow"})
        assert (cfg.rate_hz, cfg.window, cfg.mode, cfg.gains) == (2.0, 3, "slow", (1.0, 2.0))
        assert node.has_parameter("demo.rate") and not node.has_parameter("demo.mode")
        assert not node.has_parameter("demo.gains")
    finally:
        node.destroy_node()
    specs = {s.name: s for s in config_parameters(DemoConfig, prefix="p.")}
    assert specs["p.period_ns"].optional and specs["p.period_ns"].ros_default is None
    assert specs["p.labels"].array and specs["p.labels"].kind is str


@pytest.mark.parametrize(("params", "match"), [
    ({"window": 2.5}, "parameter 'window' must be of type integer"),
    ({"window": True}, "parameter 'window' must be of type integer"),
    ({"rate_hz": "quick"}, "parameter 'rate_hz' must be of type double"),
    ({"enabled": 1}, "parameter 'enabled' must be of type bool"),
    ({"labels": "/a"}, "parameter 'labels' must be of type string array"),
    ({"mode": "medium"}, "mode must be one of fast, slow"),
    ({"rate_hz": -1.0}, "rate_hz must be positive"),
])
def test_wrong_types_and_values_name_the_parameter(ctx, params, match):
    node = _node(ctx, **params)
    try:
        with pytest.raises(ConfigParameterError, match=match) as err:
            declare_config(node, DemoConfig)
        assert "params_test" in str(err.value)  # and the node
        assert isinstance(err.value, ValueError)
    finally:
        node.destroy_node()


def test_a_renamed_field_error_names_its_parameter(ctx):
    node = _node(ctx, rate=-2.0)
    try:
        with pytest.raises(ConfigParameterError, match="'rate_hz' is parameter 'rate'"):
            declare_config(node, DemoConfig, names={"rate_hz": "rate"})
    finally:
        node.destroy_node()


def test_unsupported_field_types_and_unknown_names_are_refused(ctx):
    @dataclass(frozen=True)
    class Odd:
        pair: tuple[int, int] = (1, 2)

    node = _node(ctx)
    try:
        with pytest.raises(TypeError, match=r"Odd\.pair"):
            declare_config(node, Odd)
        assert declare_config(node, Odd, values={"pair": (3, 4)}).pair == (3, 4)
        with pytest.raises(ValueError, match="no field"):
            declare_config(node, DemoConfig, names={"rate": "r"})
    finally:
        node.destroy_node()


def test_sync_node_defaults_are_sync_config_defaults(ctx):
    from fluo_mocap_bringup.nodes.sync_node import SyncNode
    from fluo_mocap_bringup.sync import SyncConfig

    node = SyncNode(context=ctx)
    try:
        assert node.config == SyncConfig()
        for f in fields(SyncConfig):
            if f.name == "frame_period_ns":  # the node's frame_period_ms (0 = estimate = None)
                assert node.get_parameter("frame_period_ms").value == 0.0 and f.default is None
                continue
            assert node.get_parameter(f.name).value == f.default, f.name
    finally:
        node.close()
        node.destroy_node()
    node = SyncNode(context=ctx, parameter_overrides=[Parameter("lock_images", value=9),
                                                      Parameter("frame_period_ms", value=66.5)])
    try:
        assert node.config == SyncConfig(lock_images=9, frame_period_ns=66_500_000)
    finally:
        node.close()
        node.destroy_node()


def test_recorder_options_come_from_recorder_config(ctx, tmp_path):
    from fluo_mocap_bringup.ros.recorder import RecorderConfig, RecorderNode

    out = tmp_path / "x.mcap"
    node = RecorderNode(context=ctx, parameter_overrides=[Parameter("output", value=str(out)),
                                                          Parameter("all", value=True)])
    try:
        assert node.config == RecorderConfig(output=str(out), all_topics=True)
    finally:
        node.close()
        node.destroy_node()


def test_a_parameter_the_node_never_declared_is_refused_by_name(ctx):
    from fluo_common.ros.params import check_declared, override_names

    argv = ["node", "--ros-args", "-p", "window:=5", "--param", "widnow:=7", "-r", "a:=b", "--", "-p", "x:=1"]
    assert override_names(argv) == ["window", "widnow"]  # remaps and what follows "--" are not parameters
    assert override_names(["node", "-p", "window:=5"]) == []  # not ROS arguments
    qualified = ["n", "--ros-args", "-p", "params_test:rate_hz:=2.0", "-p", "other:widnow:=1"]
    assert override_names(qualified, "params_test") == ["rate_hz"] and override_names(qualified) == []
    node = _node(ctx, window=5, widnow=7)
    try:
        declare_config(node, DemoConfig)
        check_declared(node, ["window", "rate_hz"])  # declared: nothing to say
        with pytest.raises(ConfigParameterError, match=r"params_test: no parameter 'widnow' \(given with -p; "
                                                       r"ROS would ignore it\); its parameters: .*window"):
            check_declared(node, ["window", "widnow"])
    finally:
        node.destroy_node()
