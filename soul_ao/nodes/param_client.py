"""Get, set and load a node's parameters through the standard ROS 2 parameter services.

What ``ros2 param get/set/load/list`` do, without ros2cli (not on PyPI): the clients of
``<node>/get_parameters``, ``set_parameters``, ``set_parameters_atomically``, ``list_parameters`` (rcl_interfaces). A refused change
comes back with the node's reason.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import yaml

from soul_ao.errors import ParameterError

SERVICE_TIMEOUT_S = 10.0


class ParamClient:
    """Parameter client of one node (``/soul/controller`` or ``controller`` under ``namespace``).

    Args:
        node: node name, absolute (``/soul/controller``) or relative to ``namespace``.
        namespace: namespace of a relative node name.
        domain_id: ROS_DOMAIN_ID (None = this process's).
        timeout_s: how long to wait for the services and each answer.
    """

    def __init__(self, node: str, *, namespace: str = "/soul", domain_id: int | None = None,
                 timeout_s: float = SERVICE_TIMEOUT_S) -> None:
        import rclpy
        from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters, SetParametersAtomically
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.target = node if node.startswith("/") else f"{namespace.rstrip('/')}/{node}"
        self.timeout_s = timeout_s
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, args=[], signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("soul_ao_param_client", context=self.context, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._get = self.node.create_client(GetParameters, f"{self.target}/get_parameters")
        self._set = self.node.create_client(SetParameters, f"{self.target}/set_parameters")
        self._set_atomic = self.node.create_client(SetParametersAtomically, f"{self.target}/set_parameters_atomically")
        self._list = self.node.create_client(ListParameters, f"{self.target}/list_parameters")

    def _call(self, client: Any, request: Any) -> Any:
        if not client.wait_for_service(timeout_sec=self.timeout_s):
            raise ParameterError(f"node {self.target}: parameter service {client.srv_name} not available "
                                 f"within {self.timeout_s:g} s (is the node running, in this ROS domain?)")
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=self.timeout_s)
        if not future.done() or future.result() is None:
            raise ParameterError(f"node {self.target}: no answer from {client.srv_name} within {self.timeout_s:g} s")
        return future.result()

    def list(self) -> list[str]:
        from rcl_interfaces.srv import ListParameters
        return sorted(self._call(self._list, ListParameters.Request()).result.names)

    def get(self, names: Sequence[str]) -> dict[str, Any]:
        """Values of ``names``; ParameterError for a parameter the node does not have."""
        from rcl_interfaces.msg import ParameterType
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        response = self._call(self._get, GetParameters.Request(names=list(names)))
        out: dict[str, Any] = {}
        for name, value in zip(names, response.values):
            if value.type == ParameterType.PARAMETER_NOT_SET:
                raise ParameterError(f"node {self.target}: parameter {name!r} is not set")
            python = parameter_value_to_python(value)
            out[name] = list(python) if not isinstance(python, (str, bytes)) and hasattr(python, "__len__") else python
        return out

    def set(self, values: dict[str, Any], *, atomic: bool = True) -> list[tuple[str, bool, str]]:
        """Set parameters; returns (name, accepted, reason) per parameter.

        ``atomic`` (default): one SetParametersAtomically request, validated by the node as a whole
        and applied all or nothing; else SetParameters, where each parameter stands alone.
        """
        from rcl_interfaces.srv import SetParameters, SetParametersAtomically
        from rclpy.parameter import Parameter

        params = [Parameter(name, value=_python_value(value)).to_parameter_msg() for name, value in values.items()]
        if atomic:
            result = self._call(self._set_atomic, SetParametersAtomically.Request(parameters=params)).result
            return [(name, result.successful, result.reason) for name in values]
        response = self._call(self._set, SetParameters.Request(parameters=params))
        return [(name, r.successful, r.reason) for name, r in zip(values, response.results)]

    def load(self, path: str | Path) -> list[tuple[str, bool, str]]:
        """Set the parameters a ``ros2 param dump``-style YAML file gives for this node."""
        return self.set(parameters_for_node(path, self.target))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

    def __enter__(self) -> "ParamClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _python_value(value: Any) -> Any:
    """A value rclpy can type: lists of ints stay ints, mixed int/float lists become floats."""
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) \
                and any(isinstance(v, float) for v in value):
            return [float(v) for v in value]
        return list(value)
    return value


def parameters_for_node(path: str | Path, node: str) -> dict[str, Any]:
    """The ``ros__parameters`` of ``node`` in a parameter YAML file (``/**``, full or short name keys)."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ParameterError(f"{path}: cannot read the parameter file: {err}") from err
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: expected a mapping of node names to ros__parameters")
    short = node.rsplit("/", 1)[-1]
    merged: dict[str, Any] = {}
    for key in ("/**", short, node.lstrip("/"), node):
        entry = data.get(key)
        if isinstance(entry, dict):
            merged.update(entry.get("ros__parameters", {}) or {})
    if not merged:
        raise ParameterError(f"{path}: no ros__parameters for node {node} (keys: {', '.join(map(str, data))})")
    return merged
